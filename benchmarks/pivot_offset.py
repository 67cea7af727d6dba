"""Pivot: replayed pushes against a face moved off its demonstrated arc, by exact offsets.

    python benchmarks/pivot_offset.py [--work DIR] [--episodes 10] [--offsets -4,-2,0,1,2,3,4,5,6]

Table 3's regime measured directly. Scripted pivot demonstrations (`--demos` from seed
`--seed`, no cameras) are replayed with `compvla eval --shift box_half_x=-s/2`: the box shorter
by s (longer for s < 0), so the pushed face stands s farther along its normal than the
demonstrated push expects at every tilt. Each offset is run with the demonstration's own k and d
and three ablations (`--ablations`): the fixed K of (30 Nm/rad, 500 N/m) with d kept
(`fixed_k`) and with the force kept (`fixed_k_force`), and stiff position control. Only the
demonstrations whose box is long enough for the largest offset are replayed (a shifted length
stays within the task's admissible range). A soft spring along the normal with a long d reaches
a face that moved away and yields to one that moved nearer; a stiff one either presses too hard
(the fixture's clamp slips) or, with its force kept, reaches 3-3.6 cm and loses a farther face
as it turns (the paper's drift failure).

Resumable: with `--work DIR` the demonstrations, the dataset and every cell's journal
(`compvla eval --out`) stay there, and a second run takes what is done. Progress per cell on
stderr; a table, then one JSON object as the last line.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

ABLATIONS = ("none", "fixed_k", "fixed_k_force", "position")


def _bin(name: str) -> str:
    exe = Path(sys.executable).with_name(name)
    return str(exe) if exe.exists() else name


def _run(cmd: list[str], log: Path) -> str:
    with log.open("w") as f:
        r = subprocess.run(cmd, stdout=subprocess.PIPE, stderr=f, text=True, cwd=ROOT)
    if r.returncode != 0:
        raise SystemExit(f"pivot_offset: {' '.join(cmd)} failed ({r.returncode}); see {log}")
    return r.stdout


def long_enough_seeds(seeds: range, offsets_m: list[float]) -> list[int]:
    """Seeds whose scene every offset can shift (`Task.shift`: within the admissible range)."""
    import numpy as np

    from services.sim.tasks.base import SceneShiftError
    from services.sim.tasks.pivot import PivotTask

    def shiftable(seed: int, offset: float) -> bool:
        try:
            PivotTask(np.random.default_rng(seed)).shift({"box_half_x": -offset / 2})
        except SceneShiftError:
            return False
        return True

    return [s for s in seeds if all(shiftable(s, o) for o in offsets_m)]


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--work", type=Path, default=None, help="keep demonstrations, dataset and cells here (resumable)")
    p.add_argument("--demos", type=int, default=20, help="scripted demonstrations to record (default 20)")
    p.add_argument("--seed", type=int, default=2000, help="first demonstration seed (default 2000)")
    p.add_argument("--episodes", type=int, default=10, help="evaluation episodes per cell (default 10)")
    p.add_argument(
        "--offsets", default="-4,-2,0,1,2,3,4,5,6", help="cm the face stands beyond its demonstrated arc (comma list)"
    )
    p.add_argument("--ablations", default=",".join(ABLATIONS), help="comma list (default: all four)")
    args = p.parse_args(argv)
    try:
        offsets_cm = [float(x) for x in args.offsets.split(",") if x.strip()]
    except ValueError:
        p.error(f"--offsets {args.offsets!r}: give a comma list of numbers (cm)")
    ablations = [a for a in args.ablations.split(",") if a]
    unknown = set(ablations) - set(ABLATIONS)
    if unknown or not offsets_cm or args.episodes < 1 or args.demos < 1:
        p.error(f"bad --ablations {sorted(unknown)} or empty --offsets, or --episodes/--demos below 1")
    work = args.work or Path(tempfile.mkdtemp(prefix="pivot_offset_"))
    work.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()

    demos = work / "demos"
    seeds = range(args.seed, args.seed + args.demos)
    if len(list(demos.glob("*.mcap"))) < args.demos:
        print(f"recording {args.demos} pivot demonstrations from seed {args.seed} into {demos}", file=sys.stderr)
        _run(
            [_bin("compvla-recorder"), "demos", "--task", "pivot", "--episodes", str(args.demos), "--seed",
             str(args.seed), "--out", str(demos), "--cameras", ""],
            work / "demos.log",
        )  # fmt: skip
    keep = long_enough_seeds(seeds, [o / 100 for o in offsets_cm])
    if not keep:
        raise SystemExit("pivot_offset: no demonstration's box is long enough for the largest offset")
    dataset = work / "dataset"
    if not (dataset / "meta" / "info.json").is_file():
        chosen = work / "chosen"
        chosen.mkdir(exist_ok=True)
        for s in keep:
            (mcap,) = demos.glob(f"*_demo-pivot-{s}.mcap")
            link = chosen / mcap.name
            if not link.exists():
                link.symlink_to(mcap.resolve())
        _run([_bin("compvla-recorder"), "convert", str(chosen), str(dataset)], work / "convert.log")
    print(f"replaying {len(keep)} demonstrations (seeds {', '.join(map(str, keep))})", file=sys.stderr)

    cells: dict[str, dict[str, dict]] = {}
    for off in offsets_cm:
        for abl in ablations:
            name = f"{abl}_{off:+g}cm"
            cmd = [_bin("compvla"), "eval", "--task", "pivot", "--policy", f"replay:{dataset}", "--episodes",
                   str(args.episodes), "--ablation", abl, "--shift", f"box_half_x={-off / 200:g}", "--json",
                   "--out", str(work / "cells" / name)]  # fmt: skip
            t = time.perf_counter()
            summary = json.loads(_run(cmd, work / f"{name}.log").strip().splitlines()[-1])
            cells.setdefault(f"{off:+g}", {})[abl] = summary
            modes = {k: v for k, v in summary["failure_modes"].items() if v}
            print(f"[{off:+g} cm, {abl}] {100 * summary['success_rate']:.0f}% {modes or ''} "
                  f"({time.perf_counter() - t:.0f} s)", file=sys.stderr, flush=True)  # fmt: skip

    print("face beyond its arc | " + " | ".join(ablations))
    for off, row in cells.items():
        parts = []
        for abl in ablations:
            s = row[abl]
            modes = ", ".join(f"{v} {k}" for k, v in s["failure_modes"].items() if v)
            parts.append(f"{100 * s['success_rate']:.0f}%" + (f" ({modes})" if modes else ""))
        print(f"{off} cm | " + " | ".join(parts))
    result = {
        "seeds": keep,
        "episodes": args.episodes,
        "success": {off: {a: row[a]["success_rate"] for a in ablations} for off, row in cells.items()},
        "failure_modes": {off: {a: row[a]["failure_modes"] for a in ablations} for off, row in cells.items()},
        "wall_s": round(time.perf_counter() - t0, 1),
    }
    print(json.dumps(result))
    return 0


if __name__ == "__main__":
    sys.exit(main())
