"""compvla-recorder: capture episodes from zenoh to MCAP; list and repair them.

`demos` records scripted teleoperated demonstrations in the sim; `convert` (MCAP -> LeRobot
dataset) turns episodes into a training set.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from shared.logs import add_logging_arguments, refuse, setup_logging
from shared.session import ConfigError, add_service_arguments, settings_from_args


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="compvla-recorder", description=__doc__.split("\n\n")[0])
    sub = p.add_subparsers(dest="command", required=True, metavar="COMMAND")
    rec = sub.add_parser(
        "record",
        help="capture every stream under the prefix into one MCAP file per episode",
        description="Episodes start on a TaskCommand 'start' and end on 'stop' (or with --episode, "
        "at once and at Ctrl-C). Partial files left by a killed recorder are repaired at start.",
    )
    rec.add_argument("--out", required=True, type=Path, help="directory for the episodes")
    rec.add_argument("--episode", help="start recording this episode now (ends at SIGINT/SIGTERM)")
    rec.add_argument("--flush-s", type=float, default=0.5, help="fsync interval: at most this much is lost on a crash")
    add_service_arguments(rec)
    ls = sub.add_parser("list", help="episodes in a directory, with their metadata")
    ls.add_argument("dir", type=Path)
    rp = sub.add_parser("repair", help="repair or discard partial episodes left by a killed recorder")
    rp.add_argument("dir", type=Path)
    dm = sub.add_parser(
        "demos",
        help="record scripted teleoperated demonstrations in the sim, unattended",
        description="A scripted operator per task drives the teleop follower (the controller's EdgeController in "
        "teleop mode over the in-process MuJoCo sim) through leader targets, feeling the contact wrench on its "
        "robot state; every stream is recorded into one MCAP file per episode, as `compvla-recorder record` "
        "records it. Default --lockstep: follower, sim, operator and recorder in this process on sim time, as "
        "fast as the CPU allows. --realtime: the follower is `compvla-controller --backend sim-inproc --teleop` "
        "(a child process, or one that runs already with --no-controller) and everything goes over zenoh in real "
        "time. Episode i uses scene seed SEED + i; seeds recorded in OUT already are skipped, interrupted ones "
        "recorded again. Then: compvla-recorder convert OUT DATASET.",
    )
    dm.add_argument("--task", required=True, help="sim task: erase, pivot, cup_dispense or pick_place")
    dm.add_argument("--episodes", type=int, default=10, help="number of demonstrations")
    dm.add_argument("--out", required=True, type=Path, help="directory for the MCAP episodes")
    dm.add_argument("--seed", type=int, default=0, help="scene seed of the first episode")
    dm.add_argument("--cameras", default="front,side,wrist", help="cameras to render and record ('' for none)")
    dm.add_argument("--camera-hz", type=float, default=30.0, help="camera rate (the paper records 30 fps)")
    dm.add_argument(
        "--camera-size",
        default="224x224",
        metavar="WxH",
        help="lockstep: rendered image size in pixels (default 224x224, the policy's; --realtime renders 224x224)",
    )
    clock = dm.add_mutually_exclusive_group()
    clock.add_argument(
        "--lockstep",
        dest="realtime",
        action="store_false",
        default=None,
        help="one process on sim time, faster than real time (the default)",
    )
    clock.add_argument(
        "--realtime",
        dest="realtime",
        action="store_true",
        default=None,
        help="the follower as its own process (compvla-controller --teleop), everything over zenoh in real time",
    )
    dm.add_argument(
        "--no-controller",
        action="store_true",
        help="--realtime: a follower (compvla-controller --teleop) runs already (implies --realtime)",
    )
    add_service_arguments(dm)
    cv = sub.add_parser(
        "convert",
        help="convert MCAP episodes into a LeRobot dataset with compliance labels (paper App. B)",
        description="Each finished episode: the F/T pipeline (load compensation, sensor -> TCP, low-pass, "
        "clipping), synchronisation to 10 Hz, TCP poses and twists by forward kinematics, stiffness and virtual "
        "displacement labels; written with lerobot's dataset writer (videos, statistics). Only succeeded "
        "episodes unless --include-failed.",
    )
    cv.add_argument("mcap_dir", type=Path, help="directory of *.mcap episodes (compvla-recorder record/demos)")
    cv.add_argument("dataset_dir", type=Path, help="new dataset directory (must not exist or be empty)")
    cv.add_argument("--repo-id", help="dataset repo id in its metadata (default local/<dataset_dir name>)")
    cv.add_argument("--cameras", help="comma list of cameras (default: every camera of the first episode)")
    cv.add_argument("--include-failed", action="store_true", help="also convert failed or interrupted episodes")
    cv.add_argument("--images", action="store_true", help="store PNG images instead of videos")
    add_logging_arguments(cv)
    from services.recorder.leader import add_arguments as add_teleop_arguments

    tp = sub.add_parser(
        "teleop",
        help="leader-follower teleoperation: a leader FR3 (pylibfranka) drives the follower, with haptic feedback",
        description="Publishes the leader FR3's TCP pose as TeleopTargets for `compvla-controller --teleop` and "
        "renders the follower's contact wrench on the leader as haptic torque (1 kHz torque control).",
    )
    add_teleop_arguments(tp)
    add_service_arguments(tp)
    return p


def cmd_list(directory: Path) -> int:
    from mcap.reader import make_reader

    if not directory.is_dir():
        print(f"compvla-recorder: {directory} is not a directory", file=sys.stderr)
        return 2
    for path in sorted(directory.glob("*.mcap")):
        with open(path, "rb") as f:
            meta = {m.name: m.metadata for m in make_reader(f).iter_metadata()}.get("episode", {})
        print(
            f"{path.name}  outcome={meta.get('outcome', '?')} messages={meta.get('messages', '?')} "
            f"duration_s={meta.get('duration_s', '?')} task={meta.get('task', '')}"
        )
    for path in sorted(directory.glob("*.mcap.partial")):
        print(f"{path.name}  PARTIAL (run: compvla-recorder repair {directory})")
    return 0


def cmd_convert(args) -> int:
    setup_logging("recorder", args.log_level, args.log_format)
    from services.recorder.convert import ConvertError, convert

    cameras = [c.strip() for c in args.cameras.split(",") if c.strip()] if args.cameras else None
    try:
        report = convert(
            args.mcap_dir,
            args.dataset_dir,
            repo_id=args.repo_id,
            cameras=cameras,
            include_failed=args.include_failed,
            use_videos=not args.images,
        )
    except (ConvertError, OSError) as exc:
        return refuse("compvla-recorder convert", exc)
    for line in report.skipped:
        print(f"skipped {line}", file=sys.stderr)
    print(
        f"{report.episodes} episodes, {report.frames} frames ({report.demo_s:.1f} s of demonstration) -> "
        f"{args.dataset_dir} in {report.wall_s:.1f} s ({report.speedup:.1f}x real time)"
    )
    return 0


def cmd_demos(args) -> int:
    import os

    from services.recorder.demos import parse_size, run_demos, run_lockstep_demos
    from services.recorder.operators import OPERATORS

    setup_logging("recorder", args.log_level, args.log_format)

    def fail(message: str) -> int:
        print(f"compvla-recorder demos: {message}", file=sys.stderr)
        return 2

    if args.task not in OPERATORS:
        return fail(f"no scripted operator for task {args.task!r} (scripted operators: {', '.join(sorted(OPERATORS))})")
    if args.episodes < 1:
        return fail("--episodes must be at least 1")
    if args.no_controller and args.realtime is False:
        return fail("--no-controller is for --realtime (a follower that runs on its own)")
    realtime = bool(args.realtime or args.no_controller)
    cameras = tuple(c.strip() for c in args.cameras.split(",") if c.strip())
    from services.sim.model import CAMERAS

    unknown = [c for c in cameras if c not in CAMERAS]
    if unknown:
        return fail(f"unknown camera(s) {', '.join(unknown)}; valid cameras: {', '.join(CAMERAS)}")
    if not args.camera_hz > 0:
        return fail(f"--camera-hz must be positive, got {args.camera_hz}")
    try:
        size = parse_size(args.camera_size)
    except ValueError as exc:
        return fail(str(exc))
    try:
        if realtime:
            if size != (224, 224):
                return fail("--camera-size needs --lockstep (compvla-controller renders 224x224)")
            from shared.service import ServiceRuntime

            settings = settings_from_args(args)
            child_env = dict(os.environ, COMPVLA_ZENOH_PORT=str(settings.port), COMPVLA_ROBOT=settings.robot)
            if settings.prefix:
                child_env["COMPVLA_PREFIX"] = settings.prefix
            with ServiceRuntime("recorder", settings) as rt:
                results = run_demos(
                    rt,
                    args.task,
                    args.episodes,
                    args.out,
                    seed=args.seed,
                    spawn_controller=not args.no_controller,
                    cameras=",".join(cameras),
                    camera_hz=args.camera_hz,
                    child_env=child_env,
                )
        else:
            keys = settings_from_args(args).keys  # the prefix the recording's keys live under
            results = run_lockstep_demos(
                args.task,
                args.episodes,
                args.out,
                seed=args.seed,
                cameras=cameras,
                camera_hz=args.camera_hz,
                camera_size=size,
                keys=keys,
            )
    except KeyboardInterrupt:
        print("compvla-recorder demos: interrupted; run it again to record the rest", file=sys.stderr)
        return 130
    except (ConfigError, OSError, TimeoutError, RuntimeError, ValueError) as exc:
        return fail(str(exc))
    recorded = [r for r in results if not r.skipped]
    ok = sum(r.state == "succeeded" for r in recorded)
    skipped = len(results) - len(recorded)
    note = f", {skipped} recorded already" if skipped else ""
    print(f"{ok}/{len(recorded)} demonstrations succeeded{note}; episodes in {args.out}")
    return 0 if results else 1


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    if args.command == "teleop":
        from services.recorder.leader import run as run_teleop

        return run_teleop(args)
    if args.command == "demos":
        return cmd_demos(args)
    if args.command == "convert":
        return cmd_convert(args)
    if args.command == "list":
        return cmd_list(args.dir)
    from services.recorder.capture import Recorder, repair

    if args.command == "repair":
        if not args.dir.is_dir():
            print(f"compvla-recorder: {args.dir} is not a directory", file=sys.stderr)
            return 2
        for r in repair(args.dir):
            print(f"{r.action}: {r.path} ({r.messages} messages){' - ' + r.detail if r.detail else ''}")
        return 0

    log = setup_logging("recorder", args.log_level, args.log_format)
    from shared.service import ServiceRuntime

    try:
        args.out.mkdir(parents=True, exist_ok=True)
        for r in repair(args.out):
            log.warning(f"{r.action} partial episode", extra={"path": str(r.path), "messages": r.messages})
        with ServiceRuntime("recorder", settings_from_args(args)) as rt:
            rec = Recorder(rt.session, rt.keys, args.out, flush_s=args.flush_s)
            rec.start()
            if args.episode:
                rec.begin(args.episode, {"source": "cli"})
            rt.set_health("ok", out=str(args.out))
            while not rt.stop_event.wait(1.0):
                rt.set_health(
                    "ok",
                    recording=rec.recording,
                    received=rec.stats.received,
                    written=rec.stats.written,
                    dropped=rec.stats.dropped,
                )
            rec.close()
    except (ConfigError, OSError) as exc:
        return refuse("compvla-recorder", exc)
    return 0


if __name__ == "__main__":
    sys.exit(main())
