"""The episode contract (shared/episode.py): the typed planned chunk every backend returns, the
backend Protocol with its declared optional parts, the one chunk builder that serve and eval share,
and the start handshake that serve and the demo recorder share."""

from __future__ import annotations

import inspect
import time

import numpy as np
import pytest
from fixtures.messages import robot_state

from shared import se3
from shared.codec import decode
from shared.episode import (
    Acknowledgements,
    BackendBase,
    EpisodeStart,
    Observation,
    PlannedChunk,
    PolicyBackend,
    ReferenceAnchor,
    to_motion_chunk,
)
from shared.keys import Keys
from shared.messages import MotionChunk, SceneObjects, TaskStatus

T = 25


def plan(**changes) -> PlannedChunk:
    fields = {
        "start": se3.pose_to_matrix(np.array([0.45, 0.0, 0.3, 0.0, 1.0, 0.0, 0.0])),
        "twists": np.tile([0.0, 0.0, 0.1, 0.02, 0.0, -0.01], (T, 1)),
        "dt": 0.1,
        "gripper": np.full(T, 0.04),
        "stiffness": np.tile([20.0, 20.0, 20.0, 300.0, 500.0, 500.0], (T, 1)),
        "displacement": np.tile([0.0, 0.0, 0.0, 0.0, 0.0, 0.01], (T, 1)),
    }
    fields.update(changes)
    return PlannedChunk(**fields)


def scene(stamp_ns: int) -> SceneObjects:
    return SceneObjects(
        stamp_ns=stamp_ns, count=1, names=["board"], poses=np.array([[0.55, 0, 0.02, 1, 0, 0, 0]]), sizes=[[0.1] * 3]
    )


# --- the planned chunk ------------------------------------------------------------------------


def test_a_planned_chunk_holds_float_arrays_of_one_horizon():
    p = plan(gripper=[0.04] * T)
    assert p.horizon == T and p.gripper.dtype == np.float64 and p.dt == 0.1
    with pytest.raises(AttributeError):
        p.dt = 0.2  # frozen: a change is a new chunk, checked again
    q = p.replace(stiffness=np.zeros((T, 6)))
    assert q is not p and not q.stiffness.any() and p.stiffness.any()
    assert not hasattr(p, "__dict__")  # slotted


@pytest.mark.parametrize(
    ("changes", "message"),
    [
        ({"twists": np.full((T, 6), np.nan)}, r"PlannedChunk.twists: non-finite values \(NaN or inf\)"),
        ({"displacement": np.full((T, 6), np.inf)}, "PlannedChunk.displacement: non-finite"),
        ({"gripper": [np.nan] * T}, "PlannedChunk.gripper: non-finite"),
        ({"stiffness": np.full((T, 6), -1.0)}, r"PlannedChunk.stiffness: must be non-negative \(N/m, Nm/rad\), got -1"),
        ({"stiffness": np.ones((T, 3))}, r"PlannedChunk.stiffness: shape \(25, 3\), expected \(25, 6\)"),
        ({"gripper": np.ones(T - 1)}, r"PlannedChunk.gripper: shape \(24,\), expected \(25,\)"),
        ({"twists": np.zeros((0, 6))}, r"PlannedChunk.twists: shape \(0, 6\), expected \(T, 6\)"),
        ({"twists": np.zeros(6)}, r"PlannedChunk.twists: shape \(6,\), expected \(T, 6\)"),
        ({"start": np.eye(3)}, r"PlannedChunk.start: shape \(3, 3\), expected \(4, 4\)"),
        ({"start": np.full((4, 4), 0.5)}, "PlannedChunk.start: not a homogeneous transform"),
        ({"dt": 0.0}, r"PlannedChunk.dt: must be in \(0, 10\] s, got 0.0"),
        ({"dt": float("nan")}, "PlannedChunk.dt: must be in"),
        ({"displacement": [["a"] * 6] * T}, "PlannedChunk.displacement: not a numeric array"),
    ],
)
def test_a_bad_field_is_refused_with_its_name(changes, message):
    with pytest.raises(ValueError, match=message):
        plan(**changes)


def test_to_motion_chunk_integrates_the_twists_from_the_start():
    p = plan()
    c = to_motion_chunk(p, seq=3, stamp_ns=7, obs_stamp_ns=5, task_id="t", policy="x")
    assert (c.seq, c.stamp_ns, c.obs_stamp_ns, c.task_id, c.policy, c.T, c.dt) == (3, 7, 5, "t", "x", T, 0.1)
    poses = se3.integrate_body_twists(p.start, p.twists, p.dt)
    np.testing.assert_allclose(c.poses, np.stack([se3.matrix_to_pose(P) for P in poses]), atol=1e-12)
    np.testing.assert_array_equal(c.stiffness, p.stiffness)
    np.testing.assert_array_equal(c.displacement, p.displacement)


# --- the backends -----------------------------------------------------------------------------


def backend_classes() -> list[type]:
    from services.policy.replay import ReplayBackend
    from services.policy.scripted import ScriptedBackend

    classes = [ScriptedBackend, ReplayBackend]
    try:
        import torch  # noqa: F401
    except ImportError:
        return classes
    from services.policy.model_backend import CompVLABackend, Pi0Backend

    return classes + [CompVLABackend, Pi0Backend]


def protocol_members() -> dict[str, object]:
    names = {n for n in PolicyBackend.__annotations__} | {
        n for n, v in vars(PolicyBackend).items() if callable(v) and not n.startswith("_")
    }
    return {n: getattr(PolicyBackend, n, None) for n in sorted(names)}


def test_every_backend_declares_the_whole_protocol():
    """Statically: every backend is a BackendBase (so the optional parts have their defaults) and
    each method of the Protocol takes the Protocol's parameters."""
    members = protocol_members()
    assert {"needs_scene", "select", "exhausted", "camera_size", "cameras", "infer", "start_episode"} <= set(members)
    for cls in backend_classes():
        assert issubclass(cls, BackendBase), cls
        for name, proto in members.items():
            assert hasattr(cls, name), f"{cls.__name__}.{name}"
            if callable(proto):
                want = list(inspect.signature(proto).parameters)
                have = list(inspect.signature(getattr(cls, name)).parameters)
                assert have[: len(want)] == want, f"{cls.__name__}.{name}{have} vs {want}"
        assert cls.infer is not BackendBase.infer, f"{cls.__name__} plans nothing"


def test_a_loaded_backend_is_a_policy_backend_and_the_spec_is_parsed_once():
    from services.cli.eval import EvalError, load_policy
    from services.policy.serve import load_backend, parse_spec

    backend = load_backend("scripted")
    assert isinstance(backend, PolicyBackend)
    assert backend.needs_scene("erase") and backend.select(0, "erase") is None and not backend.exhausted(0)
    assert backend.camera_size is None and backend.cameras == ()
    assert parse_spec("scripted") == ("scripted", "")
    for spec, message in [
        ("magic", "unknown policy spec 'magic'"),
        ("scripted:x", "unknown policy spec 'scripted:x'"),
        ("compvla:", "give the directory, compvla:DIR"),
        ("replay:/no/such/dataset", "no such dataset directory '/no/such/dataset'"),
        ("pi0:/no/such/ckpt", "no such checkpoint directory '/no/such/ckpt'"),
    ]:
        with pytest.raises(ValueError, match=message):
            load_backend(spec)
        with pytest.raises(EvalError, match=message):  # eval's is the same parser
            load_policy(spec)


def test_the_base_gives_the_optional_parts_defaults():
    class Minimal(BackendBase):
        name = "minimal"

        def infer(self, obs):
            return plan()

    b = Minimal()
    assert isinstance(b, PolicyBackend)
    assert (b.device, b.cameras, b.camera_size, b.needs_instruction) == ("cpu", (), None, False)
    assert b.check_task("any") is None and not b.needs_scene("any") and b.select(3, "any") is None
    assert b.policy_name() == "minimal" and not b.exhausted(10**18)
    b.start_episode("any", "", None)
    b.warmup()


# --- serve and eval build the same chunk ------------------------------------------------------


class Constant(BackendBase):
    """Plans one fixed chunk from wherever the arm is; records what it saw."""

    name = "constant"

    def __init__(self) -> None:
        self.seen: list[Observation] = []

    def policy_name(self) -> str:
        return "constant:test"

    def infer(self, obs: Observation) -> PlannedChunk:
        self.seen.append(obs)
        return plan(start=se3.pose_to_matrix(obs.state.tcp_pose))


@pytest.mark.parametrize("ablation", ["none", "position"])
def test_serve_and_eval_build_identical_motion_chunks_from_the_same_plan(ablation):
    """The same observation through `compvla eval`'s episode and `compvla-policy serve`'s step
    (on an in-process bus) gives the same MotionChunk but for its publication stamp."""
    pytest.importorskip("mujoco")
    from services.cli.eval import EpisodeRunner
    from services.policy.serve import Episode, PolicyServer
    from services.recorder.lockstep import LocalBus, _Runtime

    made: list[MotionChunk] = []
    evaluated = Constant()
    EpisodeRunner(evaluated, "constant", max_seconds=0.05).run("erase", 0, ablation, on_chunk=made.append)
    from_eval, obs = made[0], evaluated.seen[0]

    keys = Keys.for_robot()
    published: list[MotionChunk] = []

    def record(key: str, payload: bytes) -> None:
        if key == keys.policy_chunk:
            published.append(decode(payload, MotionChunk))

    server = PolicyServer(Constant(), _Runtime(LocalBus(record), keys), clock="robot", ablation=ablation)
    try:
        server.start_episode(Episode("", "erase", ""))
        server._state = (obs.state, time.monotonic())  # the newest RobotState, just arrived
        assert server.step(), server.status.reason
    finally:
        server.close()
    (from_serve,) = published
    assert from_serve.obs_stamp_ns == from_eval.obs_stamp_ns == obs.state.stamp_ns
    assert from_serve.policy == from_eval.policy == "constant:test"
    for name in ("seq", "dt", "T", "start_pose", "twists", "poses", "gripper", "stiffness", "displacement"):
        np.testing.assert_array_equal(getattr(from_serve, name), getattr(from_eval, name), err_msg=name)
    if ablation == "position":
        assert not from_serve.displacement.any()


# --- the start handshake ----------------------------------------------------------------------


def status(task_id: str, state: str = "running", stamp_ns: int = 1000, source: str = "sim") -> TaskStatus:
    return TaskStatus(stamp_ns=stamp_ns, task_id=task_id, task="erase", state=state, source=source)


def test_only_states_from_the_acknowledgement_on_are_the_episodes():
    acks = Acknowledgements()
    start = EpisodeStart.begin("e1", acks)
    assert not start.acknowledged and not start.fresh(robot_state(5000))
    acks.note(status("e1", "failed"))
    assert not start.acknowledge(acks) and start.refusal(status("e1", "failed")) == ""
    acks.note(status("e1", stamp_ns=1000))
    acks.note(status("e1", stamp_ns=2000))  # a republication: the first acknowledgement counts
    assert start.acknowledge(acks) and start.since_ns == 1000 and not start.acknowledge(acks)
    assert not start.fresh(robot_state(999)) and start.fresh(robot_state(1000))
    assert not start.ready(robot_state(1500), None) and start.ready(robot_state(1500), None, needs_scene=False)
    assert not start.ready(robot_state(1500), scene(999)) and start.ready(robot_state(1500), scene(1000))
    assert start.refusal(status("other", "failed")) is None


def test_an_acknowledgement_may_overtake_its_start_and_only_a_sim_resets():
    acks = Acknowledgements(keep=2)
    acks.note(status("b1", stamp_ns=7000))
    acks.note(status("f1", stamp_ns=9000, source="controller"))  # an FR3's: wall clock, no reset
    b1, f1 = EpisodeStart.begin("b1", acks), EpisodeStart.begin("f1", acks)
    assert b1.acknowledged and b1.since_ns == 7000 and f1.since_ns == 0
    assert EpisodeStart.begin("", acks).since_ns == 0  # no task id: runs at once, from any state
    acks.note(status("c1"))
    assert "b1" not in acks and "c1" in acks  # the newest `keep`
    acks.forget("c1")
    assert not EpisodeStart.begin("c1", acks).acknowledged


def _tcp_down() -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = np.diag([1.0, -1.0, -1.0])  # TCP z pointing down
    T[:3, 3] = [0.5, 0.0, 0.3]
    return T


def _plan(start: np.ndarray, twist) -> PlannedChunk:
    return PlannedChunk(
        start=start,
        twists=np.tile(np.asarray(twist, float), (T, 1)),
        dt=0.1,
        gripper=np.zeros(T),
        stiffness=np.full((T, 6), 500.0),
        displacement=np.zeros((T, 6)),
    )


def test_reference_anchor_carries_the_previous_chunks_reference_on():
    down = _tcp_down()
    anchor = ReferenceAnchor("carried")
    assert anchor.start(0, down) is down  # nothing planned yet: the measured pose
    plan = _plan(down, [0.0, 0.0, 0.2, 0.0, 0.0, 0.02])  # 2 cm/s along TCP z, turning 0.2 rad/s
    anchor.planned(1_000_000_000, plan)
    poses = se3.integrate_body_twists(down, plan.twists, plan.dt)
    np.testing.assert_allclose(anchor.start(1_200_000_000, down), poses[1], atol=1e-12)  # on a knot
    half = poses[2] @ se3.exp_se3(plan.twists[3] * 0.05)  # between knots: the screw the twist traces
    np.testing.assert_allclose(anchor.start(1_350_000_000, down), half, atol=1e-12)
    assert anchor.start(900_000_000, down) is down  # before the chunk
    assert anchor.start(1_000_000_000 + int(T * 0.1e9) + 1, down) is down  # past its end
    anchor.reset()
    assert anchor.start(1_200_000_000, down) is down


def test_reference_anchor_falls_back_to_the_measured_pose_far_from_the_reference():
    from shared.episode import ANCHOR_MAX_M

    down = _tcp_down()
    anchor = ReferenceAnchor("carried")
    anchor.planned(0, _plan(down, np.zeros(6)))
    blocked = down.copy()
    blocked[2, 3] += ANCHOR_MAX_M + 0.005  # the arm held 5.5 cm off its reference
    assert anchor.start(100_000_000, blocked) is blocked
    near = down.copy()
    near[2, 3] += ANCHOR_MAX_M - 0.005
    np.testing.assert_allclose(anchor.start(100_000_000, near), down, atol=1e-12)


def test_a_free_space_displacement_drifts_from_the_measured_pose_and_not_from_the_carried_reference():
    """Why the anchor exists: in free space the TCP settles at X_ref Exp(d). Chunks integrated from
    the measured pose walk the reference by d each chunk; carried on, the reference stays."""
    d = np.array([0.0, 0.0, 0.0, 0.0, 0.0, -0.005])  # 5 mm along -TCP z (up), no twist
    down = _tcp_down()
    for carried in (False, True):
        anchor, tcp = ReferenceAnchor("carried"), down
        for i in range(10):  # one second of chunks
            start = anchor.start(i * 100_000_000, tcp) if carried else tcp
            plan = _plan(start, np.zeros(6))
            anchor.planned(i * 100_000_000, plan)
            tcp = start @ se3.exp_se3(d)  # settled on the virtual target
        rise = tcp[2, 3] - down[2, 3]
        assert rise == pytest.approx(0.005 if carried else 0.05, abs=1e-9), carried


def test_reference_anchor_modes():
    from shared.episode import ANCHOR_CONTACT_N

    down = _tcp_down()
    plan = _plan(down, [0.0, 0.0, 0.0, 0.0, 0.0, 0.02])
    carried_pose = se3.integrate_body_twists(down, plan.twists, plan.dt)[0]
    for mode, free, touching in (
        ("measured", down, down),
        ("carried", carried_pose, carried_pose),
        ("contact", carried_pose, down),
    ):
        anchor = ReferenceAnchor(mode)
        anchor.planned(0, plan)
        np.testing.assert_allclose(anchor.start(100_000_000, down, force_n=0.0), free, atol=1e-12)
        np.testing.assert_allclose(anchor.start(100_000_000, down, force_n=ANCHOR_CONTACT_N), touching, atol=1e-12)
    with pytest.raises(ValueError, match="unknown anchor 'ref'; valid anchors: measured, carried, contact"):
        ReferenceAnchor("ref")
