"""Recorded demonstrations for tests, made the way a user makes them: `compvla-recorder demos`
(a scripted operator through the teleop follower in the MuJoCo sim, recorded over zenoh) and
`compvla-recorder convert` (the LeRobot dataset). A unique module name: the installed `tests`
package of a dependency shadows ours.
"""

from __future__ import annotations

import os
import subprocess
from pathlib import Path

from compvla_test_support import ROOT, free_port, script

CAMERAS = ("front", "wrist")


def record_demos(out: Path, task: str = "erase", seeds=(3, 4), cameras=CAMERAS, camera_hz: float = 10.0) -> Path:
    """MCAP episodes of scripted teleoperated demonstrations, one per seed (consecutive seeds)."""
    env = {k: v for k, v in os.environ.items() if not k.startswith("COMPVLA_")}
    env.update(COMPVLA_ZENOH_PORT=str(free_port()), PYTHONUNBUFFERED="1")
    cmd = [script("compvla-recorder"), "demos", "--task", task, "--episodes", str(len(seeds)), "--seed", str(seeds[0])]
    cmd += ["--out", str(out), "--cameras", ",".join(cameras), "--camera-hz", str(camera_hz), "--log-level", "warning"]
    run = subprocess.run(cmd, env=env, cwd=ROOT, capture_output=True, text=True, timeout=120 + 60 * len(seeds))
    assert run.returncode == 0, run.stderr[-3000:]
    ok = f"{len(seeds)}/{len(seeds)} demonstrations succeeded"
    assert ok in run.stdout, run.stdout + run.stderr[-2000:]
    return out


def convert_demos(mcap_dir: Path, dataset_dir: Path) -> Path:
    from services.recorder.convert import convert

    report = convert(mcap_dir, dataset_dir, progress=False)
    assert report.episodes == len(list(mcap_dir.glob("*.mcap"))), report.skipped
    return dataset_dir
