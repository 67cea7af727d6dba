"""Scripted demonstrations -> MCAP -> LeRobot dataset: the round trip.

A real run: `compvla-recorder demos` (scripted operator -> teleop follower in the MuJoCo sim,
recorded over zenoh), then `compvla-recorder convert` (lerobot's writer), then the dataset is
read back with LeRobotDataset.
"""

import json
import os

import numpy as np
import pytest
from compvla_test_support import script

from services.recorder.convert import ConvertError, contact_wrench, convert, interp, nearest, read_episode
from services.recorder.ft_pipeline import FTConfig
from services.recorder.labels import ROTATIONAL, TRANSLATIONAL
from shared import dataset as ds
from shared.kinematics import FR3Kinematics

CAMERAS = ["front", "wrist"]


@pytest.fixture(scope="module")
def demos(erase_demos):
    return erase_demos[0]


@pytest.fixture(scope="module")
def dataset_dir(erase_demos):
    return erase_demos[1]


def test_demonstration_is_recorded_with_every_stream_and_its_seed(demos):
    path = sorted(demos.glob("*.mcap"))[0]
    ep = read_episode(path)
    assert ep.metadata["outcome"] == "succeeded" and ep.metadata["seed"] == "3"
    assert ep.metadata["task"] == "erase"
    assert len(ep.state_t) > 300 and len(ep.ft) > 300  # ~100 Hz over several seconds
    assert set(CAMERAS) <= set(ep.frames)


def test_dataset_loads_with_the_contract_features(dataset_dir):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    d = LeRobotDataset("local/erase_demos", root=dataset_dir)
    assert d.fps == ds.FPS and d.num_episodes == 2
    assert d.features[ds.STATE_KEY]["shape"] == (ds.STATE_DIM,)
    assert d.features[ds.ACTION_KEY]["shape"] == (ds.ACTION_DIM,)
    assert d.features[ds.ACTION_KEY]["names"] == ds.ACTION_NAMES
    item = d[5]
    for c in CAMERAS:
        assert d.features[ds.image_key(c)]["dtype"] == "video"
        assert tuple(item[ds.image_key(c)].shape) == (3, 224, 224)
    assert item["task"] == "erase the whiteboard"
    stats = d.meta.stats
    assert stats[ds.ACTION_KEY]["mean"].shape == (ds.ACTION_DIM,)  # normalisation statistics
    metas = ds.read_episodes_meta(dataset_dir)
    assert [m["seed"] for m in metas] == [3, 4] and [m["episode_index"] for m in metas] == [0, 1]
    assert all(m["outcome"] == "succeeded" and m["wrench_source"] == "ft_raw" for m in metas)


def _frames(dataset_dir):
    import pyarrow.parquet as pq

    table = pq.read_table(sorted((dataset_dir / "data").rglob("*.parquet"))[0]).to_pandas()
    table = table[table["episode_index"] == 0]
    return np.stack(table[ds.STATE_KEY].to_numpy()), np.stack(table[ds.ACTION_KEY].to_numpy())


def test_labels_soft_along_the_board_normal_while_wiping_and_stiff_in_free_space(dataset_dir):
    state, action = _frames(dataset_dir)
    a = ds.unpack_action(action)
    k, d = a["stiffness"], a["displacement"]
    force = np.linalg.norm(d[:, 3:], axis=1) * k[:, 3]  # |f| = k_low |d|
    free, wiping = force < 0.5, force > 4.0
    assert free[:5].all(), "the episode starts in free space"
    assert np.allclose(k[free], [ROTATIONAL.k_max] * 3 + [TRANSLATIONAL.k_max] * 3, atol=1e-3)
    assert np.abs(d[free]).max() < 0.002
    assert wiping.sum() >= 15, "most of the episode wipes with force"
    assert (k[wiping, 3] < TRANSLATIONAL.k_max - 50).all() and (k[wiping, 4:] == TRANSLATIONAL.k_max).all()
    # The contact axis is the board normal: TCP z points down into the board, so d_p is mostly +z.
    dp = d[wiping, 3:]
    assert (dp[:, 2] > 0).all() and np.median(np.abs(dp[:, 2]) / np.linalg.norm(dp, axis=1)) > 0.9
    # The state is the TCP pose by FK; the action's twists integrate it to the next frame.
    T, _ = ds.pose_from_state(state)
    assert np.allclose(T[:, :3, 2] @ [0, 0, 1], -1, atol=0.05)  # TCP z down throughout
    from shared import se3

    nxt = T[0] @ se3.exp_se3(a["twist"][0] * ds.DT)
    assert np.allclose(nxt, T[1], atol=1e-4)


def test_ft_pipeline_on_the_raw_readings_agrees_with_the_sims_compensated_wrench(demos):
    ep = read_episode(sorted(demos.glob("*.mcap"))[0])
    kin = FR3Kinematics()
    t_raw, from_raw, source = contact_wrench(ep, kin, FTConfig())
    assert source == "ft_raw"
    ep.ft, ep.ft_t = [], None  # the fallback: the robot's own (statically) compensated wrench
    t_robot, from_robot, source = contact_wrench(ep, kin, FTConfig())
    assert source == "robot_state"
    common = t_robot[(t_robot >= t_raw[0]) & (t_robot <= t_raw[-1])]
    err = np.abs(interp(common, t_raw, from_raw)[:, 3:] - interp(common, t_robot, from_robot)[:, 3:]).max()
    assert err < 1.0, f"forces differ by {err:.2f} N (the inertial term is the only difference)"
    assert np.abs(from_raw[:, 3:]).max() > 4.0  # and there was contact to compare


def test_interpolation_is_time_aware_and_images_take_the_nearest_frame():
    t = np.array([0.0, 0.1, 0.3, 0.3, 0.4])  # uneven, with a duplicate stamp
    v = np.array([[0.0], [1.0], [3.0], [3.0], [4.0]])
    assert np.allclose(interp(np.array([0.05, 0.2, 0.35]), t, v)[:, 0], [0.5, 2.0, 3.5])
    assert list(nearest(np.array([0.0, 0.04, 0.06, 0.26, 0.5]), np.array([0.0, 0.1, 0.3]))) == [0, 0, 1, 2, 2]


def test_clear_errors(tmp_path, demos):
    with pytest.raises(ConvertError, match="not a directory"):
        convert(tmp_path / "missing", tmp_path / "out", progress=False)
    with pytest.raises(ConvertError, match="no episodes"):
        convert(tmp_path, tmp_path / "out", progress=False)
    busy = tmp_path / "busy"
    busy.mkdir()
    (busy / "x").write_text("keep me")
    with pytest.raises(ConvertError, match="not empty"):
        convert(demos, busy, progress=False)
    assert (busy / "x").read_text() == "keep me"


def test_cli_convert_reports_and_refuses_bad_input(tmp_path, demos):
    import subprocess

    bad = subprocess.run(
        [script("compvla-recorder"), "convert", str(tmp_path / "nope"), str(tmp_path / "ds")],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert bad.returncode == 2 and "not a directory" in bad.stderr
    ok = subprocess.run(
        [script("compvla-recorder"), "convert", str(demos), str(tmp_path / "ds"), "--images"],
        capture_output=True,
        text=True,
        timeout=120,
        env={**os.environ, "HF_HUB_OFFLINE": "1"},
    )
    assert ok.returncode == 0, ok.stderr[-2000:]
    assert "2 episodes" in ok.stdout and "real time" in ok.stdout
    info = json.loads((tmp_path / "ds" / "meta" / "info.json").read_text())
    assert info["fps"] == ds.FPS and info["features"][ds.image_key("front")]["dtype"] == "image"


def test_demos_refuse_a_task_without_an_operator():
    import subprocess

    run = subprocess.run(
        [script("compvla-recorder"), "demos", "--task", "juggle", "--out", "/tmp/never"],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert run.returncode == 2 and "no scripted operator for task 'juggle'" in run.stderr


def test_image_keys_round_trip_and_other_keys_name_no_camera():
    assert ds.image_key("wrist") == "observation.images.wrist"  # lerobot's layout, pinned
    assert all(ds.camera_of(ds.image_key(c)) == c for c in ds.CAMERAS)
    assert ds.camera_of(ds.STATE_KEY) is None and ds.camera_of("observation.image") is None


def test_pose_from_state_gives_the_nearest_rotation_even_for_a_reflection():
    from shared import se3

    rng = np.random.default_rng(0)
    n = 200
    M = np.stack([se3.exp_so3(rng.normal(size=3)) for _ in range(n)]) + rng.normal(scale=0.05, size=(n, 3, 3))
    M[::2] = M[::2] @ np.diag([1.0, 1.0, -1.0])  # det < 0: what a learned or de-normalised state can be
    assert (np.linalg.det(M[::2]) < 0).all()
    state = np.concatenate([M.reshape(n, 9), rng.normal(size=(n, 3)), rng.uniform(0.0, 0.08, (n, 1))], axis=1)
    T, gripper = ds.pose_from_state(state)
    R = T[:, :3, :3]
    np.testing.assert_allclose(R @ R.transpose(0, 2, 1), np.broadcast_to(np.eye(3), R.shape), atol=1e-12)
    np.testing.assert_allclose(np.linalg.det(R), 1.0, atol=1e-12)
    np.testing.assert_array_equal(T[:, :3, 3], state[:, 9:12])
    np.testing.assert_array_equal(T[:, 3], np.broadcast_to([0.0, 0.0, 0.0, 1.0], (n, 4)))
    np.testing.assert_array_equal(gripper, state[:, 12])
    # Nearest: no rotation close to the result is closer to the matrix it came from.
    dist = np.linalg.norm(R - M, axis=(1, 2))
    for _ in range(30):
        nudged = R @ np.stack([se3.exp_so3(w) for w in rng.normal(scale=0.05, size=(n, 3))])
        assert (np.linalg.norm(nudged - M, axis=(1, 2)) >= dist - 1e-12).all()
    # One state alone gives what it gives in a batch; an exact rotation comes back as it was.
    T0, _ = ds.pose_from_state(state[1])
    np.testing.assert_allclose(T0, T[1], atol=1e-15)
    exact = np.concatenate([R.reshape(n, 9), state[:, 9:]], axis=1)
    np.testing.assert_allclose(ds.pose_from_state(exact)[0], T, atol=1e-12)


def test_motion_and_compliance_slices_are_the_experts_channels_of_the_packed_action():
    rng = np.random.default_rng(1)
    tw, g, k, d, q = (rng.normal(size=s) for s in ((4, 6), (4,), (4, 6), (4, 6), (4, 7)))
    a = ds.pack_action(tw, g, k, d, q)
    np.testing.assert_array_equal(a[:, ds.MOTION], np.concatenate([tw, g[:, None]], axis=1).astype(np.float32))
    np.testing.assert_array_equal(a[:, ds.COMPLIANCE], np.concatenate([k, d], axis=1).astype(np.float32))
    np.testing.assert_array_equal(a[:, ds.JOINTS], q.astype(np.float32))


def test_one_dataset_frame_per_chunk_step():
    from shared.messages import CHUNK_DT_S, MotionChunk

    # A window of consecutive actions is a chunk only if a frame lasts exactly one chunk step.
    assert isinstance(ds.FPS, int) and ds.DT == CHUNK_DT_S == MotionChunk.model_fields["dt"].default


def test_read_frames_gives_each_episode_in_frame_order_and_names_what_is_missing(dataset_dir, tmp_path):
    import pyarrow.parquet as pq

    frames = ds.read_frames(dataset_dir, extra=("timestamp",))
    assert sorted(frames) == [0, 1]
    states, actions = _frames(dataset_dir)
    f = frames[0]
    assert np.array_equal(f["frame_index"], np.arange(len(states)))
    assert np.allclose(f[ds.STATE_KEY], states) and np.allclose(f[ds.ACTION_KEY], actions)
    assert np.all(np.diff(f["timestamp"]) > 0)
    with pytest.raises(ValueError, match="not a converted LeRobot dataset"):
        ds.read_frames(tmp_path)
    src = sorted((dataset_dir / "data").rglob("*.parquet"))[0]
    (tmp_path / "data").mkdir()
    pq.write_table(pq.read_table(src).drop_columns([ds.ACTION_KEY]), tmp_path / "data" / "part.parquet")
    with pytest.raises(ValueError, match=r"data/part.parquet has no column\(s\) \['action'\]"):
        ds.read_frames(tmp_path)
