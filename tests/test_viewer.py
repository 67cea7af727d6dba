"""`compvla view --save`: a recorded episode, a dataset with its labels, and zenoh live, written as
.rrd files that are read back with rerun's own reader (entity paths, row counts, values)."""

import subprocess
import threading
import time
from collections import Counter
from pathlib import Path

import numpy as np
import pytest
from compvla_test_support import script, stream_states

rr = pytest.importorskip("rerun")
from rerun.chunk import RrdReader  # noqa: E402

from shared import chunks, se3  # noqa: E402
from shared import dataset as ds  # noqa: E402
from shared.codec import decode, encode  # noqa: E402
from shared.keys import Keys  # noqa: E402
from shared.messages import ControllerStatus, RobotState  # noqa: E402


def view(*args, timeout=120):
    run = subprocess.run([script("compvla"), "view", *map(str, args)], capture_output=True, text=True, timeout=timeout)
    return run.returncode, run.stdout + run.stderr


def rows(path: Path) -> Counter:
    """Rows per entity path in an .rrd (static rows included)."""
    c = Counter()
    for chunk in RrdReader(path).stream():
        c[chunk.entity_path] += chunk.num_rows
    return c


def column(path: Path, entity: str, component: str) -> list:
    """The values of one component column of an entity, in time order (static rows left out)."""
    out = []
    for chunk in RrdReader(path).stream():
        if chunk.entity_path != entity or chunk.is_static:
            continue
        batch = chunk.to_record_batch()
        names = batch.schema.names
        name = next(n for n in names if n.endswith(component))
        times = batch.column("time").to_pylist()
        out += list(zip(times, batch.column(name).to_pylist(), strict=True))
    return [v for _, v in sorted(out, key=lambda tv: tv[0])]


def mcap_counts(path: Path) -> Counter:
    from mcap.reader import make_reader

    c = Counter()
    with path.open("rb") as f:
        for _s, _channel, message in make_reader(f).iter_messages():
            msg = decode(message.data)
            c[type(msg).__name__ if type(msg).__name__ != "CameraFrame" else f"camera:{msg.name}"] += 1
    return c


def test_view_a_recorded_episode(erase_demos, tmp_path):
    mcap_dir, _ = erase_demos
    episode = sorted(mcap_dir.glob("*.mcap"))[0]
    out = tmp_path / "episode.rrd"
    code, text = view("--mcap", episode, "--save", out)
    assert code == 0, text
    got, want = rows(out), mcap_counts(episode)
    print(text.strip(), dict(got))
    n = want["RobotState"]
    assert n > 100
    assert got["/world/tcp"] == n and got["/world/tcp/wrench"] == n
    assert got["/plots/force"] == n + 1  # + the static series names
    assert got["/cameras/front"] == want["camera:front"] > 10 and got["/cameras/wrist"] == want["camera:wrist"]
    assert got["/world/teleop_target"] == want["TeleopTarget"] > 0  # a demonstration's leader targets
    assert any(p.startswith("/world/scene/") for p in got)
    assert got["/task"] >= 2
    # The force plot is the recorded wrench, value for value.
    from mcap.reader import make_reader

    with episode.open("rb") as f:
        states = [decode(m.data) for _s, _c, m in make_reader(f).iter_messages(log_time_order=True)]
    fz = [s.wrench_tcp[5] for s in states if isinstance(s, RobotState)]
    logged = [v[2] for v in column(out, "/plots/force", "scalars")]
    np.testing.assert_allclose(sorted(logged), sorted(fz), atol=1e-9)


def test_view_a_dataset_with_its_labels(erase_demos, tmp_path):
    _, root = erase_demos
    import pyarrow.parquet as pq

    table = pq.read_table(sorted((root / "data").rglob("*.parquet"))[0]).to_pydict()
    idx = [i for i, e in enumerate(table["episode_index"]) if e == 1]
    states = np.array([table[ds.STATE_KEY][i] for i in idx])
    actions = np.array([table[ds.ACTION_KEY][i] for i in idx])
    labels = ds.labels_per_frame(float(states[0, 12]), actions)
    out = tmp_path / "dataset.rrd"
    code, text = view("--dataset", root, "--episode", 1, "--save", out)
    assert code == 0, text
    got = rows(out)
    n = len(idx)
    assert f"{n} frames" in text and "2 cameras" in text
    for entity in ("/world/tcp", "/world/tcp/stiffness", "/world/virtual_target", "/world/chunk/reference"):
        assert got[entity] == n, (entity, got)
    # Each camera: its video (static) and one frame reference per dataset frame.
    assert got["/cameras/front"] == n + 1 and got["/cameras/wrist"] == n + 1
    # The stiffness plot is the labels, frame by frame; the virtual target is X_t D(d_t).
    k = np.array(column(out, "/plots/stiffness", "scalars"))
    np.testing.assert_allclose(k, labels["stiffness"], rtol=1e-6)
    from services.controller.gic import virtual_target  # the law's own, to check the viewer's

    T, _ = ds.pose_from_state(states)
    pv = np.array(column(out, "/world/virtual_target", "positions")).reshape(n, 3)
    for i in (0, n // 2, n - 1):
        d = labels["displacement"][i]
        _, p_v = virtual_target(T[i][:3, :3], T[i][:3, 3], d)
        np.testing.assert_allclose(pv[i], p_v, atol=1e-5)
    assert np.abs(labels["displacement"][:, 3:]).max() > 0.005  # the demo pressed: the labels carry d


def test_view_chunks_virtual_target_and_energy_tank(tmp_path):
    """An episode with a policy's chunks and the controller's tank, written as the recorder does."""
    from services.recorder.capture import EpisodeWriter

    keys = Keys.for_robot()
    w = EpisodeWriter(tmp_path, "synthetic", {"task": "erase"})
    start = se3.pose_to_matrix([0.4, 0.0, 0.3, 0.0, 1.0, 0.0, 0.0])
    knots = [start] + [start @ se3.exp_se3(np.array([0, 0, 0, 0.01 * i, 0, 0.002 * i])) for i in range(1, 26)]
    d = np.tile([0.0, 0.0, 0.0, 0.0, 0.0, 0.04], (25, 1))
    k = np.tile([30.0, 30.0, 30.0, 200.0, 3000.0, 3000.0], (25, 1))
    chunk = chunks.from_knots(
        knots, 0.1, seq=0, stamp_ns=10**9, obs_stamp_ns=10**9, gripper=np.zeros(25), stiffness=k, displacement=d
    )
    w.write(keys.policy_chunk, encode(chunk), 10**9)
    for i in range(50):
        t = 10**9 + i * 10**7
        st = RobotState(
            stamp_ns=t,
            q=np.zeros(7),
            dq=np.zeros(7),
            tau_measured=np.zeros(7),
            tcp_pose=se3.matrix_to_pose(start),
            tcp_twist=np.zeros(6),
            wrench_tcp=[0, 0, 0, 0, 0, 8.0],
        )
        w.write(keys.robot_state, encode(st), t)
        if i % 10 == 0:
            cs = ControllerStatus(stamp_ns=t, mode="tracking", energy_tank_j=2.0 - 0.1 * i / 10, energy_tank_max_j=5.0)
            w.write(keys.controller_status, encode(cs), t)
    path = w.finish({"state": "succeeded"})
    out = tmp_path / "chunks.rrd"
    code, text = view("--mcap", path, "--save", out)
    assert code == 0, text
    got = rows(out)
    assert got["/world/chunk/reference"] == 1 and got["/world/chunk/reference/knots"] == 1
    assert got["/world/tcp/stiffness"] == 50 and got["/world/virtual_target"] == 50
    assert got["/plots/energy_tank"] == 5 + 1
    tank = column(out, "/plots/energy_tank", "scalars")
    assert tank[0] == pytest.approx([2.0, 5.0]) and tank[-1] == pytest.approx([1.6, 5.0])
    # At t = 1.3 s the step in force is index 2 (step i applies at obs + (i + 1) dt).
    from services.controller.gic import virtual_target

    pv = np.array(column(out, "/world/virtual_target", "positions")).reshape(50, 3)
    T2 = se3.pose_to_matrix(chunk.poses[2])
    np.testing.assert_allclose(pv[30], virtual_target(T2[:3, :3], T2[:3, 3], d[2])[1], atol=1e-6)
    half = np.array(column(out, "/world/tcp/stiffness", "half_sizes")).reshape(50, 3)
    np.testing.assert_allclose(half[0], np.array([200.0, 3000.0, 3000.0]) * 5e-5, rtol=1e-5)


def test_view_live_from_zenoh(procs, tmp_path):
    from shared.pubsub import MessagePublisher
    from shared.session import session_scope, settings_from_env

    out = tmp_path / "live.rrd"
    viewer = procs.start(script("compvla"), "view", "--save", str(out), "--duration", "6")
    settings = settings_from_env()
    with session_scope(settings) as session:
        pub = MessagePublisher(session, settings.keys.robot_state, first_put_wait_s=0)
        chunk_pub = MessagePublisher(session, settings.keys.policy_chunk, first_put_wait_s=0)
        assert pub.wait_for_subscriber(30) and chunk_pub.wait_for_subscriber(10)
        stop = threading.Event()
        pose = [0.4, 0.0, 0.3, 0.0, 1.0, 0.0, 0.0]
        thread = stream_states(pub, stop, pose)
        start = se3.pose_to_matrix(pose)
        chunk = chunks.from_knots(
            [start] * 26,
            0.1,
            seq=0,
            stamp_ns=time.time_ns(),
            obs_stamp_ns=time.time_ns(),
            gripper=np.zeros(25),
            stiffness=np.tile([30.0, 30, 30, 500, 500, 500], (25, 1)),
            displacement=np.zeros((25, 6)),
        )
        chunk_pub.put(chunk)
        stdout, stderr = viewer.communicate(timeout=60)
        stop.set()
        thread.join(2)
        pub.close()
        chunk_pub.close()
    assert viewer.returncode == 0, stderr
    got = rows(out)
    assert got["/world/tcp"] > 20 and got["/world/chunk/reference"] == 1 and got["/world/tcp/stiffness"] > 10, got


@pytest.mark.parametrize(
    "args,expect",
    [
        (["--mcap", "/nonexistent.mcap"], "no MCAP file"),
        (["--dataset", "/tmp"], "not a converted LeRobot dataset"),
    ],
)
def test_view_bad_input_is_a_clear_error(args, expect, tmp_path):
    code, text = view(*args, "--save", tmp_path / "x.rrd")
    assert code == 2 and expect in text and "Traceback" not in text, text


def test_view_unknown_episode_and_garbage_mcap(erase_demos, tmp_path):
    _, root = erase_demos
    code, text = view("--dataset", root, "--episode", 99, "--save", tmp_path / "x.rrd")
    assert code == 2 and "no episode 99 (episodes: 0, 1)" in text, text
    junk = tmp_path / "junk.mcap"
    junk.write_bytes(b"not an mcap at all" * 10)
    code, text = view("--mcap", junk, "--save", tmp_path / "y.rrd")
    assert code == 2 and "not a readable MCAP" in text and "Traceback" not in text, text


def test_eval_writes_an_rrd_per_episode(tmp_path):
    """`compvla eval --rrd DIR`: one .rrd per episode from the evaluation's own loop."""
    import json

    run = subprocess.run(
        [
            script("compvla"),
            "eval",
            "--task",
            "erase",
            "--policy",
            "scripted",
            "--episodes",
            "2",
            "--max-seconds",
            "2",
            "--rrd",
            str(tmp_path / "rrd"),
            "--out",
            str(tmp_path / "out"),
        ],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert run.returncode == 0, run.stderr[-3000:]
    files = sorted((tmp_path / "rrd").glob("*.rrd"))
    assert [f.name for f in files] == ["scripted_erase_none_ep000.rrd", "scripted_erase_none_ep001.rrd"]
    episodes = json.loads((tmp_path / "out" / "results.json").read_text())["runs"][0]["per_episode"]
    for f, ep in zip(files, episodes, strict=True):
        got = rows(f)
        states = round(ep["sim_s"] * 100)
        assert abs(got["/world/tcp"] - states) <= 1, (got["/world/tcp"], ep["sim_s"])
        assert got["/world/chunk/reference"] == ep["chunks"] > 10
        assert got["/world/tcp/stiffness"] == got["/world/tcp"]  # what the law tracked, every state
        assert got["/world/virtual_target"] == got["/world/tcp"]
        assert any(p.startswith("/world/scene/") for p in got)


def test_view_web_serves_rerun_web_viewer(procs):
    import urllib.request

    from compvla_test_support import free_port, wait_until

    web, grpc = free_port(), free_port()
    viewer = procs.start(
        script("compvla"), "view", "--web", "--web-port", str(web), "--grpc-port", str(grpc), "--duration", "20"
    )

    def page():
        try:
            with urllib.request.urlopen(f"http://127.0.0.1:{web}/", timeout=2) as r:
                return r.read().decode(errors="replace")
        except OSError:
            return ""

    assert wait_until(lambda: "Rerun" in page(), 30, step=0.5), viewer.stderr.read() if viewer.poll() else ""
    viewer.terminate()
    viewer.communicate(timeout=20)


def test_view_without_a_display_says_what_to_do(tmp_path):
    import os

    env = {k: v for k, v in os.environ.items() if k not in ("DISPLAY", "WAYLAND_DISPLAY")}
    run = subprocess.run(
        [script("compvla"), "view", "--duration", "1"], capture_output=True, text=True, env=env, timeout=60
    )
    assert run.returncode == 2 and "use --save FILE.rrd or --web" in run.stderr and "Traceback" not in run.stderr
