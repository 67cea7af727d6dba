"""`compvla-recorder demos` in lockstep (the default) against the realtime path (`--realtime`).

Both record the same erase demonstration (scene seed 3, the front camera at 10 Hz); the
lockstep one must hold the same streams and convert to a dataset with the same features.
Then: a small camera size, resuming, and the errors for bad input.
"""

import os
import subprocess

import pytest
from compvla_test_support import ROOT, free_port, script
from mcap.reader import make_reader

from shared import dataset as ds


def demos(out, *args, timeout=180):
    env = {k: v for k, v in os.environ.items() if not k.startswith("COMPVLA_")}
    env.update(COMPVLA_ZENOH_PORT=str(free_port()), PYTHONUNBUFFERED="1")
    cmd = [script("compvla-recorder"), "demos", "--task", "erase", "--out", str(out), "--log-level", "warning", *args]
    return subprocess.run(cmd, env=env, cwd=ROOT, capture_output=True, text=True, timeout=timeout)


def streams(path):
    with open(path, "rb") as f:
        reader = make_reader(f)
        meta = {m.name: m.metadata for m in reader.iter_metadata()}["episode"]
        topics = {(c.topic.split("/", 2)[2], s.name, c.message_encoding) for s, c, _ in reader.iter_messages()}
    return meta, topics


def features(root):
    from lerobot.datasets.lerobot_dataset import LeRobotDatasetMetadata

    feats = LeRobotDatasetMetadata("local/x", root=root).features
    return {k: (v["dtype"], tuple(v["shape"]), v.get("names")) for k, v in feats.items()}


@pytest.fixture(scope="module")
def recordings(tmp_path_factory):
    """(realtime dir, lockstep dir): seed 3 in real time, seeds 3 and 4 in lockstep."""
    rt, ls = tmp_path_factory.mktemp("realtime"), tmp_path_factory.mktemp("lockstep")
    cams = ["--cameras", "front", "--camera-hz", "10"]
    run = demos(rt, "--realtime", "--episodes", "1", "--seed", "3", *cams)
    assert run.returncode == 0 and "1/1 demonstrations succeeded" in run.stdout, run.stderr[-3000:]
    run = demos(ls, "--episodes", "2", "--seed", "3", *cams)
    assert run.returncode == 0 and "2/2 demonstrations succeeded" in run.stdout, run.stderr[-3000:]
    # One progress line per episode: seed, outcome, metric, sim and wall time, real-time factor.
    lines = [line for line in run.stderr.splitlines() if line.startswith("[")]
    assert len(lines) == 2 and lines[0].startswith("[1/2] seed 3: succeeded metric 1.00"), run.stderr
    assert "s sim in" in lines[1] and "x real time" in lines[1], lines
    return rt, ls


def test_lockstep_recording_holds_the_streams_of_a_realtime_one(recordings):
    rt, ls = recordings
    (rt_path,) = rt.glob("*.mcap")
    ls_paths = sorted(ls.glob("*.mcap"))
    assert len(ls_paths) == 2 and not list(ls.glob("*.partial"))
    rt_meta, rt_topics = streams(rt_path)
    for path, seed in zip(ls_paths, ("3", "4"), strict=True):
        meta, topics = streams(path)
        assert topics == rt_topics  # same keys, message types and encoding
        assert meta["outcome"] == "succeeded" and meta["seed"] == seed and meta["clock"] == "lockstep"
        assert set(rt_meta) <= set(meta) and meta["task"] == rt_meta["task"] == "erase"
    names = {t for t, _, _ in rt_topics}
    assert {"robot/state", "ft/raw", "teleop/target", "scene/objects", "task/status", "camera/front"} <= names


def test_lockstep_recording_converts_to_the_features_of_a_realtime_one(recordings, tmp_path):
    from services.recorder.convert import convert, read_episode

    rt, ls = recordings
    ep = read_episode(sorted(ls.glob("*.mcap"))[0])
    assert len(ep.state_t) > 800 and len(ep.ft) > 800 and ep.gripper_cmd is not None  # 100 Hz over ~10 s
    assert abs(float(ep.frames["front"][0][1] - ep.frames["front"][0][0]) - 0.1) < 1e-6  # 10 Hz of sim time
    r_rt = convert(rt, tmp_path / "rt_ds", progress=False)
    r_ls = convert(ls, tmp_path / "ls_ds", progress=False)
    assert (r_rt.episodes, r_ls.episodes) == (1, 2), (r_rt.skipped, r_ls.skipped)
    f_rt, f_ls = features(tmp_path / "rt_ds"), features(tmp_path / "ls_ds")
    assert f_ls == f_rt
    assert f_ls[ds.ACTION_KEY][1:] == ((ds.ACTION_DIM,), ds.ACTION_NAMES)
    assert f_ls[ds.STATE_KEY][1] == (ds.STATE_DIM,)
    assert f_ls[ds.image_key("front")][:2] == ("video", (224, 224, 3))
    metas = ds.read_episodes_meta(tmp_path / "ls_ds")
    assert [m["seed"] for m in metas] == [3, 4] and all(m["wrench_source"] == "ft_raw" for m in metas)


def test_camera_size_and_resuming(tmp_path):
    from services.recorder.convert import convert

    run = demos(tmp_path, "--episodes", "1", "--seed", "5", "--cameras", "front,wrist", "--camera-size", "48x32")
    assert run.returncode == 0 and "1/1 demonstrations succeeded" in run.stdout, run.stderr[-3000:]
    (first,) = tmp_path.glob("*.mcap")
    # A killed run left seed 6 partial: it is recorded again, seed 5 is skipped.
    partial = tmp_path / "20200101-000000_erase_demo-erase-6.mcap.partial"
    partial.write_bytes(b"\x89MCAP0\r\n")
    run = demos(tmp_path, "--episodes", "2", "--seed", "5", "--cameras", "front,wrist", "--camera-size", "48x32")
    assert run.returncode == 0, run.stderr[-3000:]
    assert "1/1 demonstrations succeeded, 1 recorded already" in run.stdout, run.stdout + run.stderr[-2000:]
    assert "[1/2] seed 5: recorded already" in run.stderr
    assert not partial.exists() and first.exists()
    paths = sorted(tmp_path.glob("*.mcap"))
    assert len(paths) == 2 and streams(paths[1])[0]["seed"] == "6"
    # Everything there already: nothing is recorded.
    run = demos(tmp_path, "--episodes", "2", "--seed", "5", "--cameras", "front,wrist", "--camera-size", "48x32")
    assert run.returncode == 0 and "0/0 demonstrations succeeded, 2 recorded already" in run.stdout, run.stdout
    assert sorted(tmp_path.glob("*.mcap")) == paths
    report = convert(tmp_path, tmp_path / "ds", use_videos=False, progress=False)
    assert report.episodes == 2
    f = features(tmp_path / "ds")
    assert f[ds.image_key("front")][:2] == f[ds.image_key("wrist")][:2] == ("image", (32, 48, 3))  # H, W, C


@pytest.mark.parametrize(
    "args, message",
    [
        (["--task", "wipe"], "no scripted operator for task 'wipe' (scripted operators: cup_dispense, erase"),
        (["--cameras", "front,top"], "unknown camera(s) top; valid cameras: front, side, wrist"),
        (["--camera-size", "64"], "camera size '64': give WIDTHxHEIGHT"),
        (["--camera-size", "4x4"], "width and height must be 16 to 2048 pixels"),
        (["--camera-hz", "0"], "--camera-hz must be positive"),
        (["--no-controller", "--lockstep"], "--no-controller is for --realtime"),
        (["--realtime", "--camera-size", "64x64"], "--camera-size needs --lockstep"),
    ],
)
def test_bad_input_is_refused_with_a_clear_error(args, message, tmp_path):
    run = demos(tmp_path / "out", "--episodes", "1", *args, timeout=60)
    assert run.returncode == 2, run.stdout + run.stderr
    assert message in run.stderr, run.stderr
    assert not list(tmp_path.rglob("*.mcap*"))


def test_an_unwritable_out_is_refused(tmp_path):
    (tmp_path / "file").write_text("")
    run = demos(tmp_path / "file" / "out", "--episodes", "1", "--cameras", "", timeout=60)
    assert run.returncode == 2 and "cannot create the output directory" in run.stderr, run.stderr
    assert "Traceback" not in run.stderr
