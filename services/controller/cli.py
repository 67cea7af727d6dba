"""compvla-controller: Edge controller: chunk scheduling, geometric impedance control and safety at 1 kHz."""

from __future__ import annotations

import argparse
import sys

from shared.logs import add_logging_arguments, setup_logging
from shared.session import ConfigError, add_zenoh_arguments, settings_from_args

from .backends import BACKENDS
from .loop import CLOCKS


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="compvla-controller",
        description="Edge controller: chunk scheduling, geometric impedance control and safety at 1 kHz. "
        "Takes MotionChunks on …/policy/chunk, publishes RobotState (100 Hz), ControllerStatus (10 Hz) "
        "and, with the in-process sim, its task status and camera frames.",
        epilog="Example: compvla-controller --backend sim-inproc --task erase --clock realtime",
    )
    p.add_argument("--backend", choices=BACKENDS, default="sim-inproc", help="robot backend")
    p.add_argument("--task", default="erase", help="sim-inproc: task scene")
    p.add_argument("--seed", type=int, default=0, help="sim-inproc: scene randomisation seed")
    p.add_argument(
        "--clock",
        choices=CLOCKS,
        default="realtime",
        help="realtime: 1 kHz paced to wall time; lockstep: sim-inproc only, as fast as it computes",
    )
    p.add_argument("--cameras", default="front,side,wrist", help="sim-inproc: comma list of cameras ('' for none)")
    p.add_argument("--camera-hz", type=float, default=10.0, help="sim-inproc: camera rate (sim time)")
    p.add_argument("--robot-ip", default="", help="fr3: the robot's address (not available yet)")
    add_zenoh_arguments(p)
    add_logging_arguments(p)
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    log = setup_logging("controller", args.log_level, args.log_format)
    if args.backend != "sim-inproc":
        print(f"compvla-controller: backend {args.backend!r} is not available yet (issue 4)", file=sys.stderr)
        return 2
    from shared.service import ServiceRuntime

    from .backends import SimInprocBackend
    from .service import ControllerService

    try:
        cameras = tuple(c.strip() for c in args.cameras.split(",") if c.strip())
        backend = SimInprocBackend(args.task, args.seed, camera_hz=args.camera_hz, cameras=cameras)
        settings = settings_from_args(args)
        with ServiceRuntime("controller", settings) as rt:
            service = ControllerService(backend, rt, clock=args.clock)
            try:
                service.run()
            finally:
                service.close()
    except (ConfigError, ValueError) as exc:
        log.error("cannot start", extra={"error": str(exc)})
        print(f"compvla-controller: {exc}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
