"""`compvla-policy train`: lerobot-train with CompVLA's defaults (a thin wrapper).

It checks the dataset directory against the layout contract (`shared.dataset`), turns its
options into lerobot-train options, prints that command line and runs lerobot's own training
entry (`lerobot.scripts.lerobot_train.main`, what the `lerobot-train` console script runs) in
this process. The same run from a shell:

    HF_HUB_OFFLINE=1 lerobot-train --policy.discover_packages_path=services.policy.compvla \\
        --policy.type=compvla --policy.preset=paper --dataset.repo_id=local/NAME \\
        --dataset.root=DIR --output_dir=OUT --batch_size=32 --steps=100000 --wandb.enable=false

(`--policy.discover_packages_path` is not needed once the `lerobot_policy_compvla` plugin
distribution is installed: lerobot imports every installed `lerobot_policy_*` distribution.)

Defaults are the paper's (Appendix A.1): AdamW at a peak learning rate of 2.5e-5, 1000 warmup
steps, cosine decay to 2.5e-6 over 30000 steps (`CompVLAConfig`'s optimiser and scheduler
presets, which lerobot-train uses), batch size 32, 100000 steps; the paper preset trains in
bfloat16 with gradient checkpointing. lerobot compresses warmup and decay proportionally when
--steps is below the decay steps. The dataset is local (`--dataset.root`; the repo id is only
a name) and the hub is off (HF_HUB_OFFLINE=1) unless --allow-hub; W&B is off.

The checkpoint of step N is OUT/checkpoints/N/pretrained_model (OUT/checkpoints/last/... is the
newest): the directory `compvla-policy serve --policy compvla:DIR` (or ``pi0:DIR`` for a
``--baseline pi0`` run) loads.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import re
import shlex
import sys
from pathlib import Path

from shared.dataset import (
    ACTION_DIM,
    ACTION_KEY,
    ACTION_NAMES,
    FPS,
    STATE_DIM,
    STATE_KEY,
    STATE_NAMES,
    camera_of,
    image_key,
)

PLUGIN_MODULE = "services.policy.compvla"
CHECKPOINT = Path("checkpoints") / "last" / "pretrained_model"


class TrainError(ValueError):
    """A training request that cannot run (bad dataset, output directory, pi0 checkpoint)."""


def add_train_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--dataset", required=True, metavar="DIR", help="LeRobot dataset directory (from compvla-recorder convert)"
    )
    p.add_argument("--out", required=True, metavar="DIR", help="run directory (lerobot's output_dir; must not exist)")
    p.add_argument(
        "--preset",
        choices=("paper", "small", "tiny"),
        default="paper",
        help="model sizes (default: paper); small: the CPU recipe (RECIPES)",
    )
    p.add_argument(
        "--baseline",
        choices=("pi0",),
        default=None,
        help="train the pi0 baseline of the same backbone instead (no compliance expert; served as pi0:DIR)",
    )
    p.add_argument("--steps", type=int, default=None, help="optimiser steps (default: the preset's recipe)")
    p.add_argument("--batch-size", type=int, default=None, help="batch size (default: the preset's recipe)")
    p.add_argument("--lr", type=float, default=None, help="peak learning rate (default: the preset's recipe)")
    p.add_argument("--warmup-steps", type=int, default=None, help="linear warmup steps (default: the recipe's)")
    p.add_argument("--decay-steps", type=int, default=None, help="cosine decay steps (default: the recipe's)")
    p.add_argument("--decay-lr", type=float, default=None, help="learning rate after the decay (default: the recipe's)")
    p.add_argument("--init-from-pi0", metavar="DIR", default=None, help="initialise from a lerobot pi0 checkpoint")
    p.add_argument("--tokenizer", metavar="DIR_OR_ID", default=None, help="PaliGemma tokenizer (paper preset)")
    p.add_argument("--device", default=None, help="torch device (default: cuda when available, else cpu)")
    p.add_argument("--num-workers", type=int, default=None, help="loader workers (default: small 0, else lerobot's 4)")
    p.add_argument("--save-freq", type=int, default=None, help="checkpoint every N steps (and after the last)")
    p.add_argument("--log-freq", type=int, default=None, help="log every N steps (default: steps/20, at most 200)")
    p.add_argument("--seed", type=int, default=None, help="seed (default: lerobot's, 1000)")
    p.add_argument("--repo-id", default=None, help="dataset name for lerobot (default: local/<directory name>)")
    p.add_argument("--resume", action="store_true", help="resume the run in --out from its last checkpoint")
    p.add_argument("--allow-hub", action="store_true", help="let lerobot and transformers reach the hub")
    p.add_argument("--dry-run", action="store_true", help="check, print the lerobot-train command line, exit")


def check_dataset(root: str | Path) -> dict:
    """The dataset's meta/info.json, checked against `shared.dataset`; TrainError when it does not fit."""
    root = Path(root)
    if not root.is_dir():
        raise TrainError(f"--dataset {root}: no such directory")
    info_path = root / "meta" / "info.json"
    if not info_path.is_file():
        raise TrainError(
            f"--dataset {root}: not a LeRobot dataset (no meta/info.json); "
            "convert a recording with `compvla-recorder convert`"
        )
    try:
        info = json.loads(info_path.read_text())
    except json.JSONDecodeError as exc:
        raise TrainError(f"--dataset {root}: meta/info.json is not valid JSON: {exc}") from exc
    features = info.get("features", {})
    problems = []
    for key, dim, names in ((STATE_KEY, STATE_DIM, STATE_NAMES), (ACTION_KEY, ACTION_DIM, ACTION_NAMES)):
        feat = features.get(key)
        if feat is None:
            problems.append(f"no {key!r} feature")
        elif list(feat.get("shape", [])) != [dim]:
            problems.append(f"{key!r} has shape {feat.get('shape')}, the layout needs [{dim}]")
        elif feat.get("names") and list(feat["names"]) != list(names):
            problems.append(f"{key!r} channels are {feat['names']}, the layout's are {list(names)}")
    cameras = [c for c in map(camera_of, features) if c is not None]
    if not cameras:
        problems.append(f"no camera feature ({image_key('<camera>')})")
    if info.get("fps") != FPS:
        problems.append(f"fps is {info.get('fps')}, the layout's is {FPS} (one chunk step per frame)")
    if not info.get("total_episodes"):
        problems.append("no episodes")
    if not (root / "meta" / "stats.json").is_file():
        problems.append("no meta/stats.json (normalisation statistics)")
    if problems:
        layout = "the CompVLA layout (shared/dataset.py)"
        raise TrainError(f"--dataset {root} does not fit {layout}: " + "; ".join(problems))
    info["cameras"] = cameras
    return info


def check_pi0_checkpoint(path: str | Path) -> None:
    root = Path(path)
    for name in ("config.json", "model.safetensors"):
        if not (root / name).is_file():
            raise TrainError(f"--init-from-pi0 {root}: no {name} (expected a lerobot pi0 checkpoint such as pi0_base)")


def _repo_id(root: Path) -> str:
    name = re.sub(r"[^A-Za-z0-9._-]+", "_", root.resolve().name).strip("._-") or "dataset"
    return f"local/{name}"


# Training recipes per preset; an option given on the command line wins. paper (and tiny, whose
# runs are tests): the paper's App. A.1 (batch 32, 100000 steps; AdamW at 2.5e-5, 1000 warmup
# steps, cosine decay to 2.5e-6 over 30000: CompVLAConfig's optimiser fields). small: trained from
# scratch on a CPU within an hour (6000 steps: 45.5 min of a quiet 2-core host; 8000 took 67), not
# fine-tuned from pi0, so a 10x higher peak rate, a short warmup and the cosine over the whole
# run; batch 16 (a step ~225 ms: benchmarks/policy.py); the batches loaded in the training
# process (a loader worker beside the trainer on two cores slows each update by more than the
# loading it takes over).
RECIPES: dict[str, dict[str, float | int | None]] = {
    "paper": {"steps": 100_000, "batch_size": 32},
    "tiny": {"steps": 100_000, "batch_size": 32},
    "small": {"steps": 6_000, "batch_size": 16, "lr": 3e-4, "warmup_steps": 300, "decay_lr": 3e-5, "num_workers": 0},
}


def apply_recipe(args: argparse.Namespace) -> argparse.Namespace:
    """Fill the options left unset from the preset's recipe (in place); the small recipe decays
    over the run's own steps."""
    for key, value in RECIPES[args.preset].items():
        if getattr(args, key, None) is None:
            setattr(args, key, value)
    if args.preset == "small" and args.decay_steps is None:
        args.decay_steps = args.steps
    return args


def lerobot_args(args: argparse.Namespace, extra: list[str] = ()) -> list[str]:
    """The lerobot-train options of a `compvla-policy train` request (extra options last: they win)."""
    apply_recipe(args)
    out = Path(args.out)
    log_freq = args.log_freq if args.log_freq is not None else min(200, max(1, args.steps // 20))
    if args.resume:
        opts = [f"--config_path={out / CHECKPOINT / 'train_config.json'}", "--resume=true", f"--steps={args.steps}"]
        opts.append(f"--log_freq={log_freq}")
        if args.save_freq is not None:
            opts.append(f"--save_freq={args.save_freq}")
        return [f"--policy.discover_packages_path={PLUGIN_MODULE}", *opts, *extra]
    dataset = Path(args.dataset)
    opts = [
        f"--policy.discover_packages_path={PLUGIN_MODULE}",
        "--policy.type=compvla",
        f"--policy.preset={args.preset}",
    ]
    if args.baseline:
        opts.append(f"--policy.variant={args.baseline}")
    if args.preset == "paper":
        opts.append("--policy.gradient_checkpointing=true")  # the paper trains with it
    for flag, field in (
        ("lr", "optimizer_lr"),
        ("warmup_steps", "scheduler_warmup_steps"),
        ("decay_steps", "scheduler_decay_steps"),
        ("decay_lr", "scheduler_decay_lr"),
        ("init_from_pi0", "init_from_pi0"),
        ("tokenizer", "tokenizer_name"),
        ("device", "device"),
    ):
        value = getattr(args, flag)
        if value is not None:
            opts.append(f"--policy.{field}={value}")
    opts += [
        f"--dataset.repo_id={args.repo_id or _repo_id(dataset)}",
        f"--dataset.root={dataset}",
        f"--output_dir={out}",
        f"--steps={args.steps}",
        f"--batch_size={args.batch_size}",
        f"--log_freq={log_freq}",
        "--wandb.enable=false",
    ]
    for flag, field in (("save_freq", "save_freq"), ("num_workers", "num_workers"), ("seed", "seed")):
        value = getattr(args, flag)
        if value is not None:
            opts.append(f"--{field}={value}")
    return [*opts, *extra]


def check_extra(extra: list[str]) -> list[str]:
    bad = [a for a in extra if not (a.startswith("--") and "=" in a)]
    if bad:
        raise TrainError(f"unrecognised arguments {bad}: further lerobot-train options go as --key=value")
    return list(extra)


def run(args: argparse.Namespace, extra: list[str] = ()) -> int:
    """Check the request, print the lerobot-train command line, run it in this process."""
    extra = check_extra(list(extra))
    apply_recipe(args)
    out = Path(args.out)
    if args.steps < 1 or args.batch_size < 1:
        raise TrainError("--steps and --batch-size must be >= 1")
    if args.resume:
        if not (out / CHECKPOINT / "train_config.json").is_file():
            raise TrainError(f"--resume: no checkpoint in {out / CHECKPOINT}")
        summary = f"resuming {out}"
    else:
        if out.exists():
            raise TrainError(f"--out {out} exists: choose a new run directory, or pass --resume to continue it")
        info = check_dataset(args.dataset)
        if args.init_from_pi0:
            check_pi0_checkpoint(args.init_from_pi0)
        summary = (
            f"dataset {args.dataset}: {info['total_episodes']} episodes, {info.get('total_frames')} frames at "
            f"{info['fps']} Hz, cameras {', '.join(info['cameras'])}; model "
            f"{args.baseline or 'compvla'} ({args.preset} preset)"
        )
    opts = lerobot_args(args, extra)
    env = "" if args.allow_hub else "HF_HUB_OFFLINE=1 "
    print(f"compvla-policy train: {summary}", flush=True)
    print(f"compvla-policy train: running {env}lerobot-train {shlex.join(opts)}", flush=True)
    if args.dry_run:
        return 0
    if not args.allow_hub:
        os.environ["HF_HUB_OFFLINE"] = "1"  # before huggingface_hub is imported (it reads it once)
    from lerobot.scripts import lerobot_train

    import services.policy.compvla  # noqa: F401  (registers --policy.type=compvla)

    from . import dataset_queries

    dataset_queries.install()  # chunk queries decode no images (lerobot's later fix)

    from .loss_curve import CSV_NAME, LossCurveError, LossRecorder, draw_run

    recorder = LossRecorder(out / CSV_NAME)
    logging.getLogger().addFilter(recorder)
    argv = sys.argv
    sys.argv = ["lerobot-train", *opts]
    try:
        lerobot_train.main()
    finally:
        sys.argv = argv
        logging.getLogger().removeFilter(recorder)
    try:
        print(f"compvla-policy train: loss curve {draw_run(out)}", flush=True)
    except (LossCurveError, OSError) as exc:  # a run shorter than one log interval; a full disk
        print(f"compvla-policy train: no loss curve ({exc})", flush=True)
    ckpt = out / CHECKPOINT
    try:
        kind = "pi0" if json.loads((ckpt / "config.json").read_text()).get("variant") == "pi0" else "compvla"
    except (OSError, json.JSONDecodeError):
        kind = "pi0" if args.baseline == "pi0" else "compvla"
    print(f"compvla-policy train: done; serve it with: compvla-policy serve --policy {kind}:{ckpt}")
    return 0
