"""Sim speed: physics step time, lockstep real-time factor without and with cameras, render time.

    python benchmarks/sim.py [--quick]

`step_us` is one `SimEnv.step` (mj_step + torque interface + safety check + task metric) with
a constant torque command, in free space. The real-time factors run the erase scene in
lockstep, as fast as possible: sim seconds per wall second, without cameras and with the
three 224x224 cameras at 10 Hz of sim time. `render_ms` is one 224x224 frame (mean over the
three cameras). The last line printed is a JSON object of the figures.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from services.sim.env import SimEnv  # noqa: E402


def run_lockstep(env: SimEnv, sim_seconds: float, cameras: bool) -> float:
    n = int(sim_seconds / env.model.opt.timestep)
    tau = np.zeros(7)
    t0 = time.perf_counter()
    for _ in range(n):
        env.step(tau)
        if cameras:
            env.frames_due()
    return sim_seconds / (time.perf_counter() - t0)


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--quick", action="store_true")
    args = p.parse_args()
    sim_s = 2.0 if args.quick else 10.0

    env = SimEnv("erase", seed=0, camera_hz=10.0)
    for _ in range(200):
        env.step(np.zeros(7))
    t0 = time.perf_counter()
    steps = 2000 if args.quick else 10000
    for _ in range(steps):
        env.step(np.zeros(7))
    step_us = (time.perf_counter() - t0) / steps * 1e6
    print(f"step: {step_us:.1f} us per 1 ms physics step", flush=True)

    env.render("front")  # the first frame pays for the GL context
    times = []
    for _ in range(3 if args.quick else 10):
        for cam in env.cameras:
            t0 = time.perf_counter()
            env.render(cam)
            times.append((time.perf_counter() - t0) * 1e3)
    render_ms = float(np.mean(times))
    print(f"render: {render_ms:.1f} ms per 224x224 frame (p50 {np.percentile(times, 50):.1f})", flush=True)

    env.reset("erase", seed=0)
    rtf_nocam = run_lockstep(env, sim_s, cameras=False)
    print(f"lockstep, no cameras: {rtf_nocam:.1f}x real time", flush=True)
    env.reset("erase", seed=0)
    rtf_3cam = run_lockstep(env, sim_s, cameras=True)
    print(f"lockstep, 3 cameras at 10 Hz: {rtf_3cam:.2f}x real time", flush=True)
    env.close()
    print(
        json.dumps(
            {
                "step_us": round(step_us, 1),
                "rtf_lockstep_nocam": round(rtf_nocam, 2),
                "rtf_lockstep_3cam": round(rtf_3cam, 3),
                "render_ms": round(render_ms, 1),
                "quick": args.quick,
            }
        )
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
