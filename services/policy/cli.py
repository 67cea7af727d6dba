"""compvla-policy: CompVLA policy: the streaming inference service and the training entry.

    compvla-policy serve --policy scripted --task erase
    compvla-policy serve --policy compvla:CHECKPOINT_DIR [--device cuda] [--instruction "erase the whiteboard"]
    compvla-policy serve --policy pi0:CHECKPOINT_DIR  (the pi0 baseline, executed by stiff position control)
    compvla-policy serve --policy replay:DATASET_DIR [--ablation none|no_virtual|position|fixed_k]
    compvla-policy train --dataset DATASET_DIR --out RUN_DIR [--preset paper|small|tiny] [--baseline pi0] ...
    compvla-policy loss-curve RUN_DIR [--log TRAIN_LOG] [--out PNG]
    compvla-policy average RUN/checkpoints/STEP ... --out DIR  (one checkpoint, the mean of their weights)

The server itself is `services/policy/serve.py`, training is lerobot-train (`services/policy/train.py`);
torch is imported only for model specs and training.
"""

from __future__ import annotations

import argparse
import sys

from services.policy.ablations import ABLATIONS
from shared.logs import refuse, setup_logging
from shared.messages import CHUNK_DT_S
from shared.session import ConfigError, add_service_arguments, settings_from_args


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="compvla-policy",
        description="CompVLA policy: the streaming inference service (observations in, MotionChunks out).",
    )
    sub = p.add_subparsers(dest="command", required=True, metavar="COMMAND")
    s = sub.add_parser(
        "serve",
        help="serve a policy over zenoh",
        description="Take the newest RobotState, camera frames and instruction from zenoh, run the policy in a "
        "worker thread and publish MotionChunks on …/policy/chunk, stamped with their observation time. "
        "Stale or incomplete observations are refused with the reason in TaskStatus and the health detail.",
    )
    s.add_argument(
        "--policy",
        required=True,
        metavar="SPEC",
        help="scripted (the task's scripted operator, no model), replay:DATASET_DIR (a converted demonstration), "
        "compvla:CHECKPOINT_DIR, pi0:CHECKPOINT_DIR",
    )
    s.add_argument(
        "--ablation",
        choices=ABLATIONS,
        default="none",
        help="serve-time ablation of the chunks' compliance (paper Sec. 5.3): no_virtual (d = 0), "
        "fixed_k (k = 30 Nm/rad, 500 N/m), position (stiff position control: k at the FR3 limits, d = 0)",
    )
    s.add_argument("--device", default=None, help="torch device for model specs (default: cuda when present, else cpu)")
    s.add_argument("--task", default="", help="start serving this task at once (else wait for a TaskCommand start)")
    s.add_argument("--instruction", default="", help="instruction when the TaskCommand carries none")
    s.add_argument("--max-obs-age", type=float, default=0.5, metavar="S", help="refuse older observations (s)")
    s.add_argument(
        "--period",
        type=float,
        default=CHUNK_DT_S,  # a chunk every chunk step
        metavar="S",
        help="start an inference every S seconds (back to back when one takes longer; 0: always back to back)",
    )
    s.add_argument(
        "--clock",
        choices=("wall", "robot"),
        default="wall",
        help="observation age against this host's wall clock, or the robot's clock (a simulator's sim time)",
    )
    add_service_arguments(s)

    from . import average, loss_curve, train

    def documented(name: str, module, **kw) -> argparse.ArgumentParser:
        """A subcommand whose description is its module's docstring, kept as written."""
        kw.setdefault("formatter_class", argparse.RawDescriptionHelpFormatter)
        return sub.add_parser(name, description=module.__doc__, **kw)

    t = documented(
        "train",
        train,
        help="train CompVLA (or the pi0 baseline) with lerobot-train",
        allow_abbrev=False,
        epilog="Further lerobot-train options (--key=value, e.g. --policy.freeze_vision_encoder=true) are passed "
        "through unchanged, after the wrapper's own: they win.",
    )
    train.add_train_arguments(t)
    c = documented("loss-curve", loss_curve, help="draw a training run's loss curve (RUN/loss.png)")
    c.add_argument("run", metavar="RUN_DIR", help="the run directory of compvla-policy train (its --out)")
    c.add_argument("--log", metavar="FILE", default=None, help="rebuild the rows from this saved lerobot-train log")
    c.add_argument("--out", metavar="PNG", default=None, help="where to draw it (default: RUN_DIR/loss.png)")
    a = documented("average", average, help="average the weights of several checkpoints of one run")
    average.add_average_arguments(a)
    return p


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args, extra = parser.parse_known_args(argv)
    if args.command == "train":
        from .train import TrainError, run

        try:
            return run(args, extra)
        except (TrainError, FileExistsError, FileNotFoundError) as exc:
            return refuse("compvla-policy train", exc)
    if args.command == "loss-curve":
        from .loss_curve import LossCurveError, draw_run

        if extra:
            parser.error(f"unrecognized arguments: {' '.join(extra)}")
        try:
            print(f"compvla-policy loss-curve: {draw_run(args.run, args.log, args.out)}")
        except LossCurveError as exc:
            return refuse("compvla-policy loss-curve", exc)
        return 0
    if args.command == "average":
        from .average import AverageError, average

        if extra:
            parser.error(f"unrecognized arguments: {' '.join(extra)}")
        try:
            out = average(args.checkpoints, args.out)
            print(f"compvla-policy average: the mean of {len(args.checkpoints)} checkpoints -> {out}")
        except AverageError as exc:
            return refuse("compvla-policy average", exc)
        return 0
    if extra:
        parser.error(f"unrecognized arguments: {' '.join(extra)}")
    log = setup_logging("policy", args.log_level, args.log_format)
    from shared.service import ServiceRuntime

    from .serve import serve

    try:
        settings = settings_from_args(args)
        with ServiceRuntime("policy", settings) as rt:
            serve(
                args.policy,
                rt,
                device=args.device,
                max_age_s=args.max_obs_age,
                period_s=args.period,
                clock=args.clock,
                task=args.task,
                instruction=args.instruction,
                ablation=args.ablation,
            )
    except (ConfigError, ValueError) as exc:
        return refuse("compvla-policy", exc, log, "cannot serve")
    return 0


if __name__ == "__main__":
    sys.exit(main())
