"""compvla-sim: the MuJoCo FR3 with gripper, wrist F/T, three cameras and the paper's tasks, over zenoh."""

from __future__ import annotations

import argparse
import sys

from services.sim.model import CAMERA_GEOMS, CAMERAS, SceneOptions
from services.sim.robot import SafetyThresholds
from services.sim.tasks import TASKS
from shared.logs import refuse, setup_logging
from shared.session import ConfigError, add_service_arguments, settings_from_args


def build_parser() -> argparse.ArgumentParser:
    tasks = ", ".join(f"{name} ({cls.instruction!r})" for name, cls in sorted(TASKS.items()))
    p = argparse.ArgumentParser(
        prog="compvla-sim",
        description="MuJoCo FR3 (franky-sim assets) with a parallel gripper, a wrist F/T sensor and cameras "
        "front/side/wrist, serving RobotState, camera frames and task status over zenoh and taking "
        "joint torque commands (without gravity, as the FR3's torque interface).",
        epilog=f"tasks: {tasks}. Example: compvla-sim --task erase --clock realtime",
    )
    p.add_argument("--task", default="erase", help=f"task scene (one of: {', '.join(sorted(TASKS))})")
    p.add_argument("--seed", type=int, default=0, help="scene randomisation seed")
    p.add_argument(
        "--clock",
        choices=["lockstep", "realtime"],
        default="realtime",
        help="lockstep: physics advances only per command; realtime: 1 kHz paced to wall time",
    )
    p.add_argument("--state-hz", type=float, default=100.0, help="RobotState rate (sim time)")
    p.add_argument("--camera-hz", type=float, default=10.0, help="camera frame rate (sim time)")
    p.add_argument("--cameras", default=",".join(CAMERAS), help="comma list of cameras to publish")
    p.add_argument("--width", type=int, default=224)
    p.add_argument("--height", type=int, default=224)
    p.add_argument(
        "--camera-geoms",
        choices=sorted(CAMERA_GEOMS),
        default=SceneOptions.camera_geoms,
        help="what the cameras draw of the arm: its collision geometry (default; ~1 ms a frame on a CPU "
        "renderer) or its visual meshes (~19 ms)",
    )
    p.add_argument("--grasp-force", type=float, default=SceneOptions.grasp_force, help="gripper force limit (N)")
    p.add_argument(
        "--max-tcp-force", type=float, default=SafetyThresholds.tcp_force, help="safety stop: external TCP force (N)"
    )
    p.add_argument(
        "--max-tcp-torque",
        type=float,
        default=SafetyThresholds.tcp_torque,
        help="safety stop: external TCP torque (Nm)",
    )
    add_service_arguments(p)
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    log = setup_logging("sim", args.log_level, args.log_format)
    if args.task not in TASKS:
        print(f"compvla-sim: unknown task {args.task!r}; valid tasks: {', '.join(TASKS)}", file=sys.stderr)
        return 2
    # Heavy imports after argument checks: --help and bad arguments answer at once.
    from services.sim.env import SimEnv
    from services.sim.server import SimServer
    from shared.service import ServiceRuntime

    try:
        cameras = tuple(c.strip() for c in args.cameras.split(",") if c.strip())
        env = SimEnv(
            args.task,
            args.seed,
            options=SceneOptions(
                width=args.width, height=args.height, grasp_force=args.grasp_force, camera_geoms=args.camera_geoms
            ),
            safety=SafetyThresholds(tcp_force=args.max_tcp_force, tcp_torque=args.max_tcp_torque),
            camera_hz=args.camera_hz,
            cameras=cameras,
        )
        settings = settings_from_args(args)
        with ServiceRuntime("sim", settings) as rt:
            server = SimServer(env, rt, clock=args.clock, state_hz=args.state_hz)
            try:
                server.run()
            finally:
                server.close()
    except (ConfigError, ValueError) as exc:
        return refuse("compvla-sim", exc, log)
    return 0


if __name__ == "__main__":
    sys.exit(main())
