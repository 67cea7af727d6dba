"""The wire codec: every message round-trips; every kind of bad payload raises CodecError only."""

import msgpack
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from shared.codec import CodecError, decode, encode
from shared.messages import (
    MESSAGE_TYPES,
    CameraFrame,
    ControllerStatus,
    FTReading,
    JointTorqueCommand,
    MotionChunk,
    RobotState,
    SceneObjects,
    ServiceHealth,
    TaskCommand,
    TaskStatus,
    TeleopTarget,
)

T = 25
IDENTITY_POSE = [0.4, 0.0, 0.3, 1.0, 0.0, 0.0, 0.0]


def chunk(**over):
    rng = np.random.default_rng(0)
    fields = dict(
        seq=3,
        stamp_ns=2_000,
        obs_stamp_ns=1_000,
        task_id="t1",
        policy="compvla",
        dt=0.1,
        T=T,
        start_pose=IDENTITY_POSE,
        twists=rng.normal(size=(T, 6)),
        poses=np.tile(IDENTITY_POSE, (T, 1)),
        gripper=np.full(T, 0.04),
        stiffness=np.full((T, 6), 300.0),
        displacement=rng.normal(size=(T, 6)) * 0.01,
    )
    fields.update(over)
    return MotionChunk(**fields)


def examples():
    return [
        chunk(),
        RobotState(
            stamp_ns=5,
            q=np.arange(7.0),
            dq=np.zeros(7),
            tau_measured=np.ones(7),
            tcp_pose=IDENTITY_POSE,
            tcp_twist=np.zeros(6),
            wrench_tcp=np.arange(6.0),
            gripper_width=0.03,
            mode="tracking",
        ),
        CameraFrame(stamp_ns=7, name="wrist", width=4, height=3, data=np.arange(36, dtype=np.uint8).reshape(3, 4, 3)),
        CameraFrame(stamp_ns=7, name="front", width=4, height=3, encoding="jpeg", data=b"\xff\xd8\xff\xe0jpeg"),
        ControllerStatus(
            stamp_ns=9,
            mode="hold",
            backend="sim",
            chunk_seq=4,
            tick_p99_us=40.5,
            clamps={"stiffness": 2},
            faults=["tracking_error"],
        ),
        TaskCommand(stamp_ns=1, command="start", task="erase", instruction="erase the whiteboard", seed=3),
        TaskStatus(stamp_ns=2, task="erase", state="running", metric=0.25, source="sim"),
        ServiceHealth(stamp_ns=3, service="sim", state="ok", detail={"task": "erase", "rate": 1.5}),
        JointTorqueCommand(stamp_ns=4, seq=2, tau=np.arange(7.0), gripper=0.04, steps=5),
        SceneObjects(
            stamp_ns=7,
            count=2,
            names=["cube", "target"],
            poses=[[0.5, 0, 0.02, 1, 0, 0, 0]] * 2,
            sizes=[[0.02] * 3] * 2,
        ),
        TeleopTarget(stamp_ns=5, seq=1, source="scripted:erase", pose=[0.4, 0, 0.3, 0, 1, 0, 0], gripper=0.02),
        FTReading(
            stamp_ns=6,
            wrench=np.arange(6.0),
            load_mass=0.73,
            load_com=[0, 0, 0.05],
            tcp_in_sensor=[0, 0, 0.1, 1, 0, 0, 0],
        ),
    ]


def test_every_message_type_has_an_example():
    assert {type(m).__name__ for m in examples()} == set(MESSAGE_TYPES)


@pytest.mark.parametrize("msg", examples(), ids=lambda m: type(m).__name__)
def test_round_trip(msg):
    out = decode(encode(msg))
    assert type(out) is type(msg)
    for name, value in msg.__dict__.items():
        got = out.__dict__[name]
        if isinstance(value, np.ndarray):
            assert got.dtype == value.dtype and got.shape == value.shape
            assert np.array_equal(got, value)
        else:
            assert got == value


def test_expected_type_is_enforced():
    with pytest.raises(CodecError, match="expected RobotState, got MotionChunk"):
        decode(encode(chunk()), RobotState)


def test_arrays_are_raw_little_endian_bytes_not_pickle():
    env = msgpack.unpackb(encode(chunk()), raw=False)
    twists = env["data"]["twists"]
    assert twists["dtype"] == "<f8" and twists["shape"] == [T, 6]
    assert np.array_equal(np.frombuffer(twists["data"], "<f8").reshape(T, 6), chunk().twists)
    assert env["type"] == "MotionChunk" and env["v"] == 1


def test_big_endian_input_is_sent_little_endian():
    be = np.arange(7.0).astype(">f8")
    msg = RobotState(
        stamp_ns=0,
        q=be,
        dq=np.zeros(7),
        tau_measured=np.zeros(7),
        tcp_pose=IDENTITY_POSE,
        tcp_twist=np.zeros(6),
        wrench_tcp=np.zeros(6),
    )
    assert np.array_equal(decode(encode(msg)).q, np.arange(7.0))


def _tamper(msg, path, value):
    env = msgpack.unpackb(encode(msg), raw=False)
    node = env
    for p in path[:-1]:
        node = node[p]
    node[path[-1]] = value
    return msgpack.packb(env, use_bin_type=True)


def _array(dtype, shape, fill=0.0):
    a = np.full(shape, fill, dtype=dtype)
    return {"__nd__": 1, "dtype": np.dtype(dtype).str, "shape": list(shape), "data": a.tobytes()}


@pytest.mark.parametrize(
    "path,value,match",
    [
        (("data", "twists"), _array("<f4", (T, 6)), r"MotionChunk\.twists: dtype <f4"),
        (("data", "twists"), _array("<f8", (T, 5)), r"MotionChunk\.twists: shape"),
        (("data", "twists"), _array("<f8", (T, 6), np.nan), r"MotionChunk\.twists: contains NaN"),
        (("data", "stiffness"), _array("<f8", (T, 6), -5.0), r"MotionChunk\.stiffness: must be non-negative"),
        (("data", "start_pose"), _array("<f8", (7,), 0.0), r"MotionChunk\.start_pose: quaternion"),
        (("data", "dt"), float("nan"), r"MotionChunk\.dt"),
        (("data", "dt"), -0.1, r"MotionChunk\.dt"),
        (("data", "T"), 24, r"MotionChunk\.twists: shape"),
        (("data", "seq"), "seven", r"MotionChunk\.seq"),
        (("data", "twists"), [[0.0] * 6] * T, r"MotionChunk\.twists: expected an encoded array"),
        (("data", "twists"), {"__nd__": 1, "dtype": "|O", "shape": [1], "data": b"x"}, "not allowed"),
        (("data", "twists"), {"__nd__": 1, "dtype": "<f8", "shape": [T, 6], "data": b"short"}, "needs 1200 bytes"),
        (("data", "twists"), {"__nd__": 1, "dtype": "<f8", "shape": [-1], "data": b""}, "non-negative"),
        (("data", "extra_field"), 1, r"MotionChunk\.extra_field"),
        (("v",), 99, "schema version 99"),
        (("type",), "Nope", "unknown message type"),
    ],
)
def test_bad_fields_name_the_field(path, value, match):
    with pytest.raises(CodecError, match=match):
        decode(_tamper(chunk(), path, value))


def test_missing_field():
    env = msgpack.unpackb(encode(chunk()), raw=False)
    del env["data"]["poses"]
    with pytest.raises(CodecError, match=r"MotionChunk\.poses"):
        decode(msgpack.packb(env, use_bin_type=True))


def test_camera_frame_shape_must_match_its_size():
    frame = CameraFrame(stamp_ns=1, name="side", width=4, height=3, data=np.zeros((3, 4, 3), np.uint8))
    with pytest.raises(CodecError, match=r"CameraFrame\.data: rgb8 shape"):
        decode(_tamper(frame, ("data", "width"), 5))


def test_oversize_payload():
    with pytest.raises(CodecError, match="exceeds the limit"):
        decode(encode(chunk()), max_bytes=1000)
    big = CameraFrame(stamp_ns=1, name="x", width=2000, height=1000, data=np.zeros((1000, 2000, 3), np.uint8))
    with pytest.raises(CodecError, match="exceeds the limit"):
        decode(encode(big), max_bytes=1 << 20)


def test_not_bytes():
    with pytest.raises(CodecError):
        decode("a string")  # type: ignore[arg-type]


@settings(max_examples=300)
@given(st.binary(max_size=512))
def test_random_bytes_raise_only_codec_error(payload):
    try:
        decode(payload)
    except CodecError:
        pass


@settings(max_examples=200)
@given(st.integers(0, 5611))
def test_truncated_payloads_raise_codec_error(cut):
    payload = encode(chunk())
    with pytest.raises(CodecError):
        decode(payload[:cut])


@settings(max_examples=200)
@given(st.integers(0, 10_000), st.integers(0, 255))
def test_corrupted_bytes_raise_only_codec_error(pos, byte):
    payload = bytearray(encode(chunk()))
    payload[pos % len(payload)] = byte
    try:
        decode(bytes(payload))
    except CodecError:
        pass


@settings(max_examples=100)
@given(
    st.recursive(
        st.none()
        | st.booleans()
        | st.integers(-(2**63), 2**63 - 1)
        | st.floats()
        | st.text(max_size=8)
        | st.binary(max_size=8),
        lambda c: st.lists(c, max_size=4) | st.dictionaries(st.text(max_size=8), c, max_size=4),
        max_leaves=20,
    )
)
def test_wellformed_msgpack_of_any_shape_raises_only_codec_error(obj):
    for envelope in (obj, {"type": "MotionChunk", "v": 1, "data": obj}):
        try:
            decode(msgpack.packb(envelope, use_bin_type=True))
        except CodecError:
            pass


def test_construction_rejects_nan_and_shapes():
    from pydantic import ValidationError

    with pytest.raises(ValidationError):
        chunk(twists=np.full((T, 6), np.inf))
    with pytest.raises(ValidationError):
        chunk(gripper=np.zeros(T + 1))


def test_scene_objects_name_their_count_and_look_up_by_name():
    with pytest.raises(ValueError, match="names"):
        SceneObjects(stamp_ns=1, count=2, names=["cube"], poses=[[0, 0, 0, 1, 0, 0, 0]] * 2, sizes=[[0.1] * 3] * 2)
    sc = SceneObjects(stamp_ns=1, count=1, names=["cube"], poses=[[0.5, 0.1, 0.02, 1, 0, 0, 0]], sizes=[[0.02] * 3])
    assert np.allclose(sc.pose("cube")[:3, 3], [0.5, 0.1, 0.02])
    with pytest.raises(KeyError, match="objects: cube"):
        sc.pose("target")


@pytest.mark.parametrize("msg", examples(), ids=lambda m: type(m).__name__)
def test_the_envelope_header_is_the_type_and_stamp_of_the_full_decode(msg):
    from shared.codec import decode_envelope, envelope_header

    payload = encode(msg)
    env = decode_envelope(payload)
    assert envelope_header(payload) == (env["type"], env["data"].get("stamp_ns"))


@settings(max_examples=200)
@given(st.binary(max_size=256))
def test_the_envelope_header_of_garbage_raises_only_codec_error(payload):
    from shared.codec import envelope_header

    try:
        type_name, stamp = envelope_header(payload)
    except CodecError:
        return
    assert isinstance(type_name, str) and (stamp is None or isinstance(stamp, int))
