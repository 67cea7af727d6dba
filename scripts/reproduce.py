"""Reproduce the learned-policy results from nothing: demonstrations, dataset, training, evaluation.

    python scripts/reproduce.py [--work DIR] [--tasks erase,pivot,cup_dispense,pick_place]
                                [--demos 100] [--steps N] [--episodes 20] [--stages S1,S2,...]
                                [--max-seconds 20] [--candidates 4] [--select-episodes 5]
                                [--train-seeds 1000,...] [--redo STAGE] [--jobs 2] [--dry-run]

(`make reproduce` runs it with the defaults into runs/reproduce.) Stages, in order:

- `demos`: `compvla-recorder demos` in lockstep, `--demos` per task from scene seed 1000 (the
  evaluation's seeds 0.. stay held out), the small preset's cameras (front and wrist, 64x64 at
  the dataset's 10 Hz), every task into one MCAP directory; `--jobs` tasks at a time;
- `convert`: `compvla-recorder convert --images` of that directory into one LeRobot dataset
  (every task, each frame labelled with its episode's instruction: one multi-task dataset; PNG
  frames, which a data loader on two cores reads fast enough, unlike AV1 video);
- `train_compvla`, `train_pi0`: `compvla-policy train --preset small` (lerobot-train), CompVLA
  and the pi0 baseline of the same backbone, on that dataset; with `--jobs` >= 2 both at once,
  the cores shared between them (OMP_NUM_THREADS); a checkpoint every 500 steps; each model once
  per `--train-seeds` seed (lerobot's `seed`; default 1000, lerobot's own: WORK/runs/<model>,
  another seed S: WORK/runs/<model>_s<S>), `--jobs` runs at a time;
- `select`: each model's checkpoint for the table, chosen on validation scenes of its own (seeds
  500.., apart from the demonstrations' and the evaluation's): `--candidates` checkpoints from the
  run's second half, the last among them, each run `--select-episodes` episodes a task with
  `--perturb`; the best mean of the tasks' metrics wins (a tie: the later step), over every
  training seed's candidates (on CPU one seed's checkpoints can erase 10% where another's erase
  90%). The scores and the choice go to WORK/select/selected.json;
- `eval`: the cells of `compvla eval --table` (Table 1, and Tables 2 and 3's ablations of CompVLA)
  with both selected checkpoints (the last ones without a selection) on held-out seeds with
  `--perturb` and `--max-seconds`, `--jobs` cells at a time, each into WORK/eval/cells/ with its
  own journal; the journals are then joined into WORK/eval/episodes.jsonl and `compvla eval
  --table` writes the tables, results.json and plots from it without running an episode again.

Every stage is resumable: a finished stage is skipped, the recorder skips the episodes it has,
training resumes from its last checkpoint, the selection and the evaluation from their cells'
episode journals. `--redo STAGE` runs a stage again from nothing; a stage that runs makes every
stage after it run again from nothing too (its inputs changed). The time and the output size of
each stage go to WORK/stages.json and are printed as a table at the end.
"""

from __future__ import annotations

import argparse
import json
import os
import shlex
import shutil
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
TASKS = ("erase", "pivot", "cup_dispense", "pick_place")
STAGES = ("demos", "convert", "train_compvla", "train_pi0", "select", "eval")
DEMO_SEED = 1000  # demonstrations' first scene seed; the evaluation runs seeds 0.. (held out)
SELECT_SEED = 500  # validation scenes for choosing a checkpoint: neither trained on nor evaluated
SAVE_FREQ = 500  # steps between checkpoints
CAMERAS, CAMERA_SIZE, CAMERA_HZ = "front,wrist", "64x64", 10  # the small preset's inputs
POLICIES = ("compvla", "pi0")
TRAIN_SEED = 1000  # lerobot's default seed: its run is WORK/runs/<model>, another seed's WORK/runs/<model>_s<seed>


class ReproduceError(Exception):
    """Bad input, or a stage that failed: the message says which and why."""


def _bin(name: str) -> str:
    """The project's console script beside this interpreter (the venv's), else on PATH."""
    exe = Path(sys.executable).with_name(name)
    return str(exe) if exe.exists() else name


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--work", type=Path, default=ROOT / "runs" / "reproduce", help="work directory")
    p.add_argument("--tasks", default=",".join(TASKS), help="comma list of sim tasks (default: all four)")
    p.add_argument("--demos", type=int, default=100, help="demonstrations per task (default 100, the paper's)")
    p.add_argument("--steps", type=int, default=None, help="training steps per model (default: the small recipe's)")
    p.add_argument("--episodes", type=int, default=20, help="evaluation episodes per cell (default 20)")
    p.add_argument(
        "--max-seconds", type=float, default=20.0, help="sim time limit of an evaluation episode (default 20)"
    )
    p.add_argument(
        "--candidates", type=int, default=4, help="checkpoints a model's selection compares (default 4; 1: the last)"
    )
    p.add_argument(
        "--select-episodes", type=int, default=5, help="validation episodes a task and checkpoint (default 5)"
    )
    p.add_argument("--stages", default=",".join(STAGES), help=f"comma list of stages to run ({', '.join(STAGES)})")
    p.add_argument(
        "--train-seeds",
        default=str(TRAIN_SEED),
        metavar="S1,S2,...",
        help=f"training seeds, one run of each model per seed; select chooses among them all (default {TRAIN_SEED})",
    )
    p.add_argument("--redo", action="append", default=[], metavar="STAGE", help="run STAGE even if it is done")
    p.add_argument(
        "--jobs", type=int, default=2, help="recordings, trainings or evaluation cells at a time (default 2)"
    )
    p.add_argument("--device", default=None, help="torch device for training and evaluation (default: cuda if any)")
    p.add_argument("--dry-run", action="store_true", help="print each stage's commands, run nothing")
    args = p.parse_args(argv)
    args.tasks = [t.strip() for t in args.tasks.split(",") if t.strip()]
    args.stages = [s.strip() for s in args.stages.split(",") if s.strip()]
    args.train_seeds = parse_seeds(args.train_seeds)
    check_args(args)
    return args


def parse_seeds(text: str) -> list[int]:
    """`--train-seeds 1000,2` -> [1000, 2]: whole numbers >= 0, each once, at least one."""
    seeds = []
    for item in (t.strip() for t in text.split(",")):
        if not item.isdigit():
            raise ReproduceError(f"--train-seeds {text!r}: {item!r} is not a seed (a whole number >= 0)")
        if int(item) in seeds:
            raise ReproduceError(f"--train-seeds {text!r}: seed {int(item)} is given twice")
        seeds.append(int(item))
    return seeds


def check_args(args: argparse.Namespace) -> None:
    unknown = [t for t in args.tasks if t not in TASKS]
    if unknown or not args.tasks:
        raise ReproduceError(f"--tasks: unknown task(s) {unknown or '(none)'}; the tasks are {', '.join(TASKS)}")
    for flag in ("stages", "redo"):
        bad = [s for s in getattr(args, flag) if s not in STAGES]
        if bad:
            raise ReproduceError(f"--{flag}: unknown stage(s) {bad}; the stages are {', '.join(STAGES)}")
    for flag in ("demos", "episodes", "jobs", "candidates", "select_episodes"):
        if getattr(args, flag) < 1:
            raise ReproduceError(f"--{flag.replace('_', '-')} must be >= 1, got {getattr(args, flag)}")
    if args.steps is not None and args.steps < 1:
        raise ReproduceError(f"--steps must be >= 1, got {args.steps}")
    validation = range(SELECT_SEED, SELECT_SEED + args.select_episodes)
    held = (("evaluation's", range(args.episodes)), ("demonstrations'", range(DEMO_SEED, DEMO_SEED + args.demos)))
    for name, seeds in held:
        if set(validation) & set(seeds):
            raise ReproduceError(
                f"--select-episodes {args.select_episodes}: validation seeds {validation.start}-{validation.stop - 1}"
                f" overlap the {name} seeds {seeds.start}-{seeds.stop - 1}"
            )
    if not args.max_seconds > 0:
        raise ReproduceError(f"--max-seconds must be positive, got {args.max_seconds}")
    work = args.work
    if work.exists() and not work.is_dir():
        raise ReproduceError(f"--work {work}: exists and is not a directory")
    probe = work if work.exists() else next((p for p in work.parents if p.exists()), Path("/"))
    if not os.access(probe, os.W_OK):
        raise ReproduceError(f"--work {work}: {probe} is not writable")


class Stages:
    """WORK/stages.json: for each finished stage its wall time, output size and end time."""

    def __init__(self, work: Path) -> None:
        self.path = work / "stages.json"
        self.done: dict[str, dict] = json.loads(self.path.read_text()) if self.path.is_file() else {}

    def mark(self, stage: str, seconds: float, output: Path | list[Path], **extra) -> None:
        outputs = output if isinstance(output, list) else [output]
        self.done[stage] = {"seconds": round(seconds, 1), "bytes": sum(du(o) for o in outputs),
                            "output": ", ".join(map(str, outputs)), **extra}  # fmt: skip
        self.done[stage]["finished"] = time.strftime("%Y-%m-%dT%H:%M:%S")
        self.path.parent.mkdir(parents=True, exist_ok=True)
        tmp = self.path.with_suffix(".tmp")
        tmp.write_text(json.dumps(self.done, indent=1))
        tmp.replace(self.path)  # never a half-written record

    def finished(self, stage: str, args: argparse.Namespace) -> bool:
        """Whether `stage` is recorded done as `args` would run it (a training: for the same seeds)."""
        rec = self.done.get(stage)
        if rec is None:
            return False
        return not stage.startswith("train_") or rec.get("train_seeds", [TRAIN_SEED]) == args.train_seeds


def du(path: Path) -> int:
    if path.is_file():
        return path.stat().st_size
    return sum(p.stat().st_size for p in path.rglob("*") if p.is_file()) if path.is_dir() else 0


def checkpoint(run: Path, step: int | None = None) -> Path:
    """A training run's checkpoint at `step` (lerobot's zero-padded folder), or its last."""
    return run / "checkpoints" / ("last" if step is None else f"{step:06d}") / "pretrained_model"


def train_runs(args: argparse.Namespace, name: str) -> list[tuple[int, Path]]:
    """(seed, run folder) of each of model `name`'s trainings, in `--train-seeds` order."""
    runs = args.work / "runs"
    return [(seed, runs / (name if seed == TRAIN_SEED else f"{name}_s{seed}")) for seed in args.train_seeds]


def final_steps(args: argparse.Namespace) -> int:
    from services.policy.train import RECIPES

    return int(args.steps if args.steps is not None else RECIPES["small"]["steps"])


def save_freq(args: argparse.Namespace) -> int:
    """Every SAVE_FREQ steps (a resume loses no more), denser on a short run so it has checkpoints to choose from."""
    return min(SAVE_FREQ, max(1, final_steps(args) // 4))


def saved_steps(run: Path) -> list[int]:
    """The steps of a run's saved checkpoints, in order."""
    folder = run / "checkpoints"
    if not folder.is_dir():
        return []
    found = (p for p in folder.iterdir() if p.name.isdigit() and (p / "pretrained_model" / "config.json").is_file())
    return sorted(int(p.name) for p in found)


def candidate_steps(saved: list[int], n: int) -> list[int]:
    """The `n` checkpoints a selection compares: the last, and the saved ones nearest to n - 1 more
    evenly spaced back to the run's half way (earlier ones have not yet learned the tasks)."""
    if not saved:
        return []
    last = saved[-1]
    targets = [last * (1.0 - i / (2 * (n - 1))) for i in range(n)] if n > 1 else [last]
    return sorted({min(saved, key=lambda s, t=t: (abs(s - t), -s)) for t in targets})


def selection_path(args: argparse.Namespace) -> Path:
    return args.work / "select" / "selected.json"


def model_checkpoint(args: argparse.Namespace, name: str) -> Path:
    """The checkpoint the table evaluates: the select stage's choice, else the last one."""
    path = selection_path(args)
    if path.is_file():
        chosen = json.loads(path.read_text()).get(name)
        if chosen is not None:
            return Path(chosen["checkpoint"])
    return checkpoint(train_runs(args, name)[0][1])


def commands(stage: str, args: argparse.Namespace) -> tuple[list[list[str]], Path | list[Path]]:
    """The commands of a stage (run in parallel for demos, one after the other otherwise) and its output."""
    w = args.work
    demos, dataset = w / "demos", w / "dataset"
    if stage == "demos":
        return [
            [
                _bin("compvla-recorder"),
                "demos",
                "--task",
                task,
                "--episodes",
                str(args.demos),
                "--seed",
                str(DEMO_SEED),
                "--out",
                str(demos),
                "--cameras",
                CAMERAS,
                "--camera-size",
                CAMERA_SIZE,
                "--camera-hz",
                str(CAMERA_HZ),
            ]  # fmt: skip
            for task in args.tasks
        ], demos
    if stage == "convert":
        # PNG frames, not AV1 video: seeking video frames cannot feed the training on two cores.
        cmd = [_bin("compvla-recorder"), "convert", str(demos), str(dataset), "--cameras", CAMERAS, "--images"]
        return [cmd], dataset
    if stage in ("train_compvla", "train_pi0"):
        runs = train_runs(args, stage.removeprefix("train_"))
        return [train_command(args, stage, seed, run) for seed, run in runs], [run for _, run in runs]
    if stage == "select":
        return select_cells(args), w / "select"
    if stage == "eval":
        return eval_cells(args), w / "eval"
    raise ReproduceError(f"unknown stage {stage!r}")


def train_command(args: argparse.Namespace, stage: str, seed: int, run: Path) -> list[str]:
    """`compvla-policy train` of one training stage and seed into `run` (resumed where it has a checkpoint)."""
    dataset = args.work / "dataset"
    cmd = [_bin("compvla-policy"), "train", "--dataset", str(dataset), "--out", str(run), "--preset", "small"]
    cmd += ["--save-freq", str(save_freq(args))]
    if stage == "train_pi0":
        cmd += ["--baseline", "pi0"]
    if args.steps is not None:
        cmd += ["--steps", str(args.steps)]
    if seed != TRAIN_SEED:
        cmd += ["--seed", str(seed)]
    if (run / "checkpoints" / "last" / "pretrained_model" / "train_config.json").is_file():
        cmd.append("--resume")
    return cmd + (["--device", args.device] if args.device else [])


def _policy_spec(args: argparse.Namespace, name: str) -> str:
    return f"{name}:{model_checkpoint(args, name)}"


def _eval_common(args: argparse.Namespace, episodes: int | None = None, seed: int = 0) -> list[str]:
    """The options every cell and the table share: a journal is taken only under the same settings."""
    device = ["--device", args.device] if args.device else []
    n = args.episodes if episodes is None else episodes
    return ["--episodes", str(n), "--seed", str(seed), "--perturb", "--max-seconds", str(args.max_seconds), *device]


def select_cell(args: argparse.Namespace, run: Path, step: int, task: str) -> Path:
    """WORK/select/cells/<run>_<step>_<task>: one candidate's validation episodes of one task."""
    return args.work / "select" / "cells" / f"{run.name}_{step:06d}_{task}"


def candidates(args: argparse.Namespace, run: Path) -> list[int]:
    """The steps the selection compares of training `run`: of its saved checkpoints, or (before it
    has trained: a dry run) of those its training will save."""
    saved = saved_steps(run)
    if not saved:
        final, every = final_steps(args), save_freq(args)
        saved = sorted({*range(every, final + 1, every), final})
    return candidate_steps(saved, args.candidates)


def select_cells(args: argparse.Namespace) -> list[list[str]]:
    """One `compvla eval` a model, candidate checkpoint and task on the validation seeds, each into
    WORK/select/cells/<model>_<step>_<task> (its own journal)."""
    cells = []
    for name in POLICIES:
        for run, step in ((r, step) for _, r in train_runs(args, name) for step in candidates(args, r)):
            spec = f"{name}:{checkpoint(run, step)}"
            for task in args.tasks:
                out = select_cell(args, run, step, task)
                cells.append([_bin("compvla"), "eval", "--task", task, "--policy", spec,
                              *_eval_common(args, args.select_episodes, SELECT_SEED), "--out", str(out)])  # fmt: skip
    return cells


def candidate_label(seed: int, step: int) -> str:
    """A candidate's key in selected.json: its step, and its training seed where not the default."""
    return str(step) if seed == TRAIN_SEED else f"s{seed}/{step}"


def candidate_name(seed: int, step: int) -> str:
    """A candidate in words: `step N`, or `seed S step N` for a training seed other than the default."""
    return f"step {step}" if seed == TRAIN_SEED else f"seed {seed} step {step}"


def choose_checkpoints(args: argparse.Namespace) -> dict:
    """Score every candidate of every training seed from its cells' results (the mean over tasks
    of each task's mean metric), keep the best of each model (a tie: the later step, then the
    seed given first), write WORK/select/selected.json and print the scores."""
    chosen = {}
    for name in POLICIES:
        scores: dict[tuple[int, int], dict[str, float]] = {}
        for seed, run in train_runs(args, name):
            for step in candidates(args, run):
                per_task = {}
                for task in args.tasks:
                    path = select_cell(args, run, step, task) / "results.json"
                    try:
                        per_task[task] = float(json.loads(path.read_text())["runs"][0]["metric_mean"])
                    except (OSError, ValueError, KeyError, IndexError) as exc:
                        msg = f"select: no result for {name} {candidate_name(seed, step)} on {task} in {path}: {exc}"
                        raise ReproduceError(msg) from exc
                scores[(seed, step)] = {**per_task, "mean": sum(per_task.values()) / len(per_task)}
        order = {seed: i for i, seed in enumerate(args.train_seeds)}
        seed, step = max(scores, key=lambda k: (round(scores[k]["mean"], 9), k[1], -order[k[0]]))
        run = dict(train_runs(args, name))[seed]
        chosen[name] = {"step": step, "train_seed": seed, "checkpoint": str(checkpoint(run, step)),
                        "scores": {candidate_label(*k): sc for k, sc in scores.items()}}  # fmt: skip
        print(f"[select] {name}: " + ", ".join(f"{candidate_name(*k)} {sc['mean']:.3f}" for k, sc in scores.items())
              + f" -> {candidate_name(seed, step)}", flush=True)  # fmt: skip
    record = {"seed": SELECT_SEED, "episodes": args.select_episodes, "tasks": args.tasks, **chosen}
    path = selection_path(args)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".tmp")
    tmp.write_text(json.dumps(record, indent=1))
    tmp.replace(path)
    return record


def eval_cells(args: argparse.Namespace) -> list[list[str]]:
    """One `compvla eval` a cell of the table, each into its own WORK/eval/cells/ folder (journal).

    Tables 2 and 3 ablate the compliance expert, so their cells run for CompVLA only (pi0's are
    n/a in the table, as `compvla eval --table` reports them)."""
    from services.cli.eval import table_plan

    cells = []
    for name in POLICIES:
        for task, ablation in table_plan(args.tasks):
            if ablation != "none" and name != "compvla":
                continue
            out = args.work / "eval" / "cells" / f"{name}_{task}_{ablation}"
            cells.append([_bin("compvla"), "eval", "--task", task, "--ablation", ablation,
                          "--policy", _policy_spec(args, name), *_eval_common(args), "--out", str(out)])  # fmt: skip
    return cells


def eval_tables(args: argparse.Namespace) -> list[tuple[list[str], Path]]:
    """`compvla eval --table` over the joined journal: the whole table, or one a task for a subset."""
    out = args.work / "eval"
    base = [_bin("compvla"), "eval", "--table", *(a for n in POLICIES for a in ("--policy", _policy_spec(args, n))),
            *_eval_common(args)]  # fmt: skip
    if set(args.tasks) == set(TASKS):
        return [([*base, "--out", str(out)], out)]
    return [([*base, "--task", task, "--out", str(out / task)], out / task) for task in args.tasks]


def join_journals(cells: Path, out: Path, task: str | None = None) -> int:
    """Every episode of the cells' journals (of `task`, or all) into OUT/episodes.jsonl, once each.

    A cell's cut-off last line (a crash) is left out: its cell ran again before this join, so the
    episode is in the journal whole. Returns the number of episodes in OUT's journal."""
    seen: dict[tuple, str] = {}
    for path in sorted(cells.glob("*/episodes.jsonl")) + [out / "episodes.jsonl"]:
        if not path.is_file():
            continue
        for line in path.read_text().splitlines():
            try:
                e = json.loads(line)
                key = (e["policy"], e["task"], e["ablation"], int(e["episode"]["seed"]))
            except (ValueError, KeyError, TypeError):
                continue
            if task is None or e["task"] == task:
                seen.setdefault(key, line)
    out.mkdir(parents=True, exist_ok=True)
    tmp = out / "episodes.jsonl.tmp"
    tmp.write_text("".join(f"{line}\n" for line in seen.values()))
    tmp.replace(out / "episodes.jsonl")
    return len(seen)


def check_inputs(stage: str, args: argparse.Namespace) -> None:
    """What a stage needs from the stages before it, or a clear error naming the stage to run."""
    w = args.work
    if stage == "convert" and not any((w / "demos").glob("*.mcap")):
        raise ReproduceError(f"convert: no demonstrations in {w / 'demos'}: run the demos stage first")
    if stage.startswith("train_") and not (w / "dataset" / "meta" / "info.json").is_file():
        raise ReproduceError(f"{stage}: no dataset in {w / 'dataset'}: run the convert stage first")
    if stage == "select":
        for name in POLICIES:
            for _, run in train_runs(args, name):
                if not saved_steps(run):
                    raise ReproduceError(f"select: no {name} checkpoint in {run}: run train_{name} first")
    if stage == "eval":
        for name in POLICIES:
            if not (model_checkpoint(args, name) / "config.json").is_file():
                raise ReproduceError(f"eval: no {name} checkpoint in {w / 'runs' / name}: run train_{name} first")


def prepare(stage: str, args: argparse.Namespace, fresh: bool = False) -> tuple[list[list[str]], Path | list[Path]]:
    """A stage's commands and output (a training's: one run a seed), its stale output removed first.

    `fresh`: the stage's earlier output is stale (redone, or a stage before it ran since)."""
    output = commands(stage, args)[1]
    for out in output if isinstance(output, list) else [output]:
        if out.exists() and (fresh or stage == "convert"):
            # a converter interrupted half-way also leaves a dataset it cannot append to
            shutil.rmtree(out)
    cmds = commands(stage, args)[0]  # after the removal: whether training resumes depends on it
    if stage.startswith("train_"):
        selection_path(args).unlink(missing_ok=True)  # it chose among this model's earlier checkpoints
        for cmd, run in zip(cmds, output, strict=True):
            if run.exists() and "--resume" not in cmd:
                shutil.rmtree(run)  # stopped before its first checkpoint: nothing to resume from
    return cmds, output


def threads_env(parallel: int) -> dict[str, str] | None:
    """The environment of `parallel` torch processes at once: the cores shared out, not oversubscribed."""
    if parallel < 2:
        return None
    return {**os.environ, "OMP_NUM_THREADS": str(max(1, (os.cpu_count() or 1) // parallel))}


def run_commands(tagged: list[tuple[str, list[str]]], parallel: int, on_done=None) -> None:
    """Run (stage, command) pairs `parallel` at a time; `on_done(stage)` when a stage's last one ends.

    A command that fails stops the others and raises, naming its stage."""
    env = threads_env(min(parallel, len(tagged)))
    pending = list(tagged)
    running: list[tuple[subprocess.Popen, str, list[str]]] = []
    try:
        while pending or running:
            while pending and len(running) < parallel:
                stage, cmd = pending.pop(0)
                print(f"[{stage}] $ {shlex.join(cmd)}", flush=True)
                running.append((subprocess.Popen(cmd, cwd=ROOT, env=env), stage, cmd))
            for proc, stage, cmd in list(running):
                if proc.poll() is None:
                    continue
                running.remove((proc, stage, cmd))
                if proc.returncode != 0:
                    raise ReproduceError(f"{stage}: {shlex.join(cmd[:3])} ... exited with {proc.returncode}")
                left = [s for s, _ in pending] + [s for _, s, _ in running]
                if on_done is not None and stage not in left:
                    on_done(stage)
            time.sleep(0.2)
    finally:
        for proc, _, _ in running:  # on failure or Ctrl-C: nothing left running on its own
            proc.terminate()
        for proc, _, _ in running:
            proc.wait()


def run_eval_tables(args: argparse.Namespace) -> None:
    """Join the cells' journals and let `compvla eval --table` write the tables from them."""
    cells = args.work / "eval" / "cells"
    for cmd, out in eval_tables(args):
        task = None if out == args.work / "eval" else out.name
        n = join_journals(cells, out, task)
        print(f"[eval] {n} episode(s) joined into {out / 'episodes.jsonl'}", flush=True)
        run_commands([("eval", cmd)], 1)


def _rank(stage: str) -> int:
    """A stage's place in the order; the two trainings share theirs (neither is the other's input)."""
    return STAGES.index("train_compvla") if stage.startswith("train_") else STAGES.index(stage)


def main(argv: list[str] | None = None) -> int:
    try:
        args = parse_args(argv)
        stages = Stages(args.work)
        t_all = time.monotonic()
        todo = []
        for stage in [s for s in STAGES if s in args.stages]:
            stale = any(_rank(t) < _rank(stage) for t in todo)  # a stage before it runs: its inputs change
            if stages.finished(stage, args) and stage not in args.redo and not stale:
                rec = stages.done[stage]
                print(f"[{stage}] done already ({rec['seconds']:.0f} s, {rec['bytes'] / 1e6:.1f} MB): skipped")
            else:
                todo.append(stage)
        if args.dry_run:
            for stage in todo:
                for cmd in commands(stage, args)[0]:
                    print(f"[{stage}] would run: {shlex.join(cmd)}")
                if stage == "eval":
                    if "select" in todo:
                        print("[eval] (each model's checkpoint: the one the select stage chooses)")
                    for cmd, _ in eval_tables(args):
                        print(f"[eval] would run (after joining the cells' journals): {shlex.join(cmd)}")
            return 0
        ran: set[int] = set()  # the ranks of the stages run in this invocation: those after them start afresh
        while todo:
            # the two trainings share the machine when --jobs allows; every other stage runs alone
            group = [s for s in todo if s.startswith("train_")] if todo[0].startswith("train_") else [todo[0]]
            group = group if args.jobs >= 2 else group[:1]
            for stage in group:
                check_inputs(stage, args)
            t0 = time.monotonic()
            tagged, outputs = [], {}
            for stage in group:
                print(f"[{stage}] starting", flush=True)
                fresh = stage in args.redo or any(r < _rank(stage) for r in ran)
                cmds, outputs[stage] = prepare(stage, args, fresh=fresh)
                tagged += [(stage, cmd) for cmd in cmds]

            def finished(stage: str, t0=t0, outputs=outputs) -> None:
                if stage == "select":
                    choose_checkpoints(args)
                if stage == "eval":
                    run_eval_tables(args)
                extra = {"train_seeds": args.train_seeds} if stage.startswith("train_") else {}
                stages.mark(stage, time.monotonic() - t0, outputs[stage], **extra)
                rec = stages.done[stage]
                print(f"[{stage}] finished in {rec['seconds']:.0f} s, {rec['bytes'] / 1e6:.1f} MB in {rec['output']}")

            parallel = args.jobs if group[0] in ("demos", "select", "eval") else min(args.jobs, len(tagged))
            run_commands(tagged, parallel, on_done=finished)
            ran |= {_rank(s) for s in group}
            todo = [s for s in todo if s not in group]
        print(f"\n{'stage':14s} {'wall s':>8s} {'MB':>9s}  output")
        for stage in STAGES:
            if stage in stages.done:
                r = stages.done[stage]
                print(f"{stage:14s} {r['seconds']:8.0f} {r['bytes'] / 1e6:9.1f}  {r['output']}")
        print(f"this run: {time.monotonic() - t_all:.0f} s; results: {args.work / 'eval'}", flush=True)
        return 0
    except ReproduceError as exc:
        print(f"reproduce: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("reproduce: interrupted; run it again to resume", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
