"""Recorder throughput: sustained capture of three 224x224 cameras at 30 fps and state at 100 Hz.

    python benchmarks/recorder.py [--quick]
    python benchmarks/recorder.py --lockstep [--episodes 10] [--task erase]

A second process publishes the paper's streams (three rgb8 cameras at 30 fps, RobotState at
100 Hz) for a fixed time; this process records them as one episode with the real recorder
(`services.recorder.capture.Recorder`) and counts what reached the MCAP file against what
was published. Then the recorded episode is converted into a LeRobot dataset by the real
converter (`services.recorder.convert`: F/T pipeline, 10 Hz sync, FK, labels, three videos
encoded by lerobot's writer): `convert_speedup` is seconds of demonstration converted per second
of wall time (the frames are noise, the worst case for the video encoder). The last line
printed is a JSON object.

`--lockstep`: `compvla-recorder demos` in lockstep (services.recorder.demos.run_lockstep_demos)
for one episode (scene seed 0) per camera setup: none, 2 cameras at 64x64 and 96x96, 3 at 96x96,
each at the dataset's 10 Hz (shared.dataset.FPS). Per setup: the real-time factor (sim s per
wall s; per CPU s of this process too, what an idle core would give) and the MCAP size per
episode. Then `--episodes` episodes (seeds 0..N-1) with the last setup are recorded and
converted: conversion time and dataset size.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "tests"))  # tests/fixtures: the message builders


def publisher(seconds: float) -> None:
    from fixtures.messages import robot_state

    from shared.keys import Keys
    from shared.messages import CameraFrame
    from shared.pubsub import MessagePublisher
    from shared.session import session_scope

    keys = Keys.for_robot()
    rng = np.random.default_rng(0)
    with session_scope() as s:
        import zenoh

        cams = [
            MessagePublisher(s, keys.camera(n), first_put_wait_s=10, congestion_control=zenoh.CongestionControl.BLOCK)
            for n in ("front", "side", "wrist")
        ]
        state = MessagePublisher(
            s, keys.robot_state, first_put_wait_s=10, congestion_control=zenoh.CongestionControl.BLOCK
        )
        print("ready", flush=True)
        sys.stdin.readline()
        counts = {"camera": 0, "state": 0}
        t0 = time.monotonic()
        next_cam, next_state = t0, t0
        while time.monotonic() - t0 < seconds:
            now = time.monotonic()
            if now >= next_state:
                state.put(robot_state(time.time_ns(), tcp_pose=(0.4, 0, 0.3, 1, 0, 0, 0)))
                counts["state"] += 1
                next_state += 0.01
            if now >= next_cam:
                for pub, name in zip(cams, ("front", "side", "wrist"), strict=True):
                    # Fresh noise every frame: incompressible, the worst case for the writer.
                    img = rng.integers(0, 255, size=(224, 224, 3), dtype=np.uint8)
                    pub.put(CameraFrame(stamp_ns=time.time_ns(), name=name, width=224, height=224, data=img))
                    counts["camera"] += 1
                next_cam += 1 / 30
            time.sleep(max(0.0, min(next_cam, next_state) - time.monotonic()))
        print(json.dumps(counts), flush=True)


def _size_mb(path: Path) -> float:
    files = [path] if path.is_file() else [f for f in path.rglob("*") if f.is_file()]
    return sum(f.stat().st_size for f in files) / 1e6


def lockstep(task: str, episodes: int) -> int:
    from services.recorder.convert import convert
    from services.recorder.demos import run_lockstep_demos
    from shared import dataset as ds

    setups = [
        ("no cameras", (), (224, 224)),
        ("2 cameras 64x64", ("front", "wrist"), (64, 64)),
        ("2 cameras 96x96", ("front", "wrist"), (96, 96)),
        ("3 cameras 96x96", ("front", "side", "wrist"), (96, 96)),
    ]
    root = Path(tempfile.mkdtemp(prefix="compvla-lockstep-bench-"))
    figures = {"task": task, "camera_hz": ds.FPS, "setups": []}
    try:
        for label, cameras, size in setups:
            out = root / label.replace(" ", "_")
            cpu0, wall0 = time.process_time(), time.perf_counter()
            (r,) = run_lockstep_demos(task, 1, out, seed=0, cameras=cameras, camera_hz=ds.FPS, camera_size=size)
            cpu, wall = time.process_time() - cpu0, time.perf_counter() - wall0
            (path,) = out.glob("*.mcap")
            row = {
                "setup": label,
                "outcome": r.state,
                "sim_s": round(r.sim_s, 2),
                "episode_wall_s": round(r.wall_s, 2),
                "realtime_factor": round(r.realtime_factor, 2),
                "cpu_realtime_factor": round(r.sim_s / cpu, 2),  # with setup: a lower bound
                "wall_s_with_setup": round(wall, 2),
                "mcap_mb": round(_size_mb(path), 2),
            }
            figures["setups"].append(row)
            print(
                f"{label}: {r.state}, {r.sim_s:.1f} s sim in {r.wall_s:.1f} s wall = {r.realtime_factor:.2f}x real "
                f"time ({row['cpu_realtime_factor']:.2f}x per CPU second), MCAP {row['mcap_mb']:.2f} MB per episode",
                flush=True,
            )
        label, cameras, size = setups[-1]
        out = root / "batch"
        wall0 = time.perf_counter()
        results = run_lockstep_demos(task, episodes, out, seed=0, cameras=cameras, camera_hz=ds.FPS, camera_size=size)
        rec_wall = time.perf_counter() - wall0
        sim = sum(r.sim_s for r in results)
        ok = sum(r.state == "succeeded" for r in results)
        report = convert(out, root / "dataset", progress=False)
        batch = {
            "setup": label,
            "episodes": episodes,
            "succeeded": ok,
            "record_wall_s": round(rec_wall, 1),
            "record_realtime_factor": round(sim / rec_wall, 2),
            "mcap_mb": round(_size_mb(out), 1),
            "converted_episodes": report.episodes,
            "convert_wall_s": round(report.wall_s, 1),
            "convert_demo_s": round(report.demo_s, 1),
            "dataset_mb": round(_size_mb(root / "dataset"), 2),
        }
        figures["batch"] = batch
        print(
            f"{episodes} episodes ({label}, {ok} succeeded): recorded {sim:.1f} s sim in {rec_wall:.1f} s "
            f"({batch['record_realtime_factor']:.2f}x real time), MCAP {batch['mcap_mb']:.1f} MB; converted "
            f"{report.episodes} in {report.wall_s:.1f} s ({report.demo_s:.1f} s of demonstration), dataset "
            f"{batch['dataset_mb']:.2f} MB",
            flush=True,
        )
    finally:
        shutil.rmtree(root, ignore_errors=True)
    print(json.dumps(figures))
    return 0


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--quick", action="store_true")
    p.add_argument("--lockstep", action="store_true", help="lockstep demos: real-time factor, MCAP and dataset sizes")
    p.add_argument("--task", default="erase", help="--lockstep: the task (default erase)")
    p.add_argument("--episodes", type=int, default=10, help="--lockstep: episodes recorded and converted (default 10)")
    p.add_argument("--role", help=argparse.SUPPRESS)
    p.add_argument("--seconds", type=float, default=0, help=argparse.SUPPRESS)
    args = p.parse_args()
    if args.role == "publisher":
        publisher(args.seconds)
        return 0
    if args.lockstep:
        return lockstep(args.task, args.episodes)
    seconds = 5.0 if args.quick else 30.0
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        os.environ["COMPVLA_ZENOH_PORT"] = str(sock.getsockname()[1])

    from mcap.reader import make_reader

    from services.recorder.capture import Recorder
    from shared.keys import Keys
    from shared.session import session_scope

    out = Path(tempfile.mkdtemp(prefix="compvla-rec-bench-"))
    child = subprocess.Popen(
        [sys.executable, __file__, "--role", "publisher", "--seconds", str(seconds)],
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        text=True,
    )
    with session_scope() as s:
        rec = Recorder(s, Keys.for_robot(), out)
        rec.start()
        rec.begin("bench")
        assert child.stdout.readline().strip() == "ready"
        time.sleep(1.0)  # routes established before the clock starts
        child.stdin.write("go\n")
        child.stdin.flush()
        published = json.loads(child.stdout.readline())
        time.sleep(1.0)
        rec.end({"outcome": "bench"})
        rec.close()
        child.wait(10)
    [path] = list(out.glob("*.mcap"))
    with open(path, "rb") as f:
        stats = make_reader(f).get_summary().statistics
    from services.recorder.convert import convert

    report = convert(out, out / "dataset", include_failed=True, progress=False)
    total_published = published["camera"] + published["state"]
    captured = int(stats.message_count)
    size_mb = path.stat().st_size / 1e6
    print(
        f"published {total_published} messages in {seconds:g} s "
        f"({published['camera']} frames, {published['state']} states)"
    )
    print(
        f"captured {captured}, dropped {total_published - captured} (recorder queue drops: {rec.stats.dropped}); "
        f"file {size_mb:.1f} MB ({size_mb / seconds:.1f} MB/s)"
    )
    print(
        f"converted {report.demo_s:.1f} s of demonstration ({report.frames} frames at 10 Hz, 3 videos) "
        f"in {report.wall_s:.1f} s: {report.speedup:.1f}x real time"
    )
    print(
        json.dumps(
            {
                "captured": captured,
                "published": total_published,
                "dropped": total_published - captured,
                "queue_dropped": rec.stats.dropped,
                "mb_per_s": round(size_mb / seconds, 2),
                "convert_speedup": round(report.speedup, 2),
                "quick": args.quick,
            }
        )
    )
    shutil.rmtree(out, ignore_errors=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
