"""Recorder throughput: sustained capture of three 224x224 cameras at 30 fps and state at 100 Hz.

    python benchmarks/recorder.py [--quick]

A second process publishes the paper's streams (three rgb8 cameras at 30 fps, RobotState at
100 Hz) for a fixed time; this process records them as one episode with the real recorder
(`services.recorder.capture.Recorder`) and counts what reached the MCAP file against what
was published. Then the recorded episode is converted into a LeRobot dataset by the real
converter (`services.recorder.convert`: F/T pipeline, 10 Hz sync, FK, labels, three videos
encoded by lerobot's writer): `convert_speedup` is seconds of demonstration converted per second
of wall time (the frames are noise, the worst case for the video encoder). The last line
printed is a JSON object.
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


def publisher(seconds: float) -> None:
    from shared.keys import Keys
    from shared.messages import CameraFrame, RobotState
    from shared.pubsub import MessagePublisher
    from shared.session import session_scope

    keys = Keys.for_robot()
    rng = np.random.default_rng(0)
    z7 = np.zeros(7)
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
                state.put(
                    RobotState(
                        stamp_ns=time.time_ns(),
                        q=z7,
                        dq=z7,
                        tau_measured=z7,
                        tcp_pose=[0.4, 0, 0.3, 1, 0, 0, 0],
                        tcp_twist=np.zeros(6),
                        wrench_tcp=np.zeros(6),
                    )
                )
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


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--quick", action="store_true")
    p.add_argument("--role", help=argparse.SUPPRESS)
    p.add_argument("--seconds", type=float, default=0, help=argparse.SUPPRESS)
    args = p.parse_args()
    if args.role == "publisher":
        publisher(args.seconds)
        return 0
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
