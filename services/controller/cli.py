"""compvla-controller: Edge controller: chunk scheduling, geometric impedance control and safety at 1 kHz."""

from __future__ import annotations

import argparse
import sys

from shared.compliance import DAMPING_FORMS
from shared.logs import refuse, setup_logging
from shared.session import ConfigError, add_service_arguments, settings_from_args

from .backends import BACKENDS
from .loop import CLOCKS


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="compvla-controller",
        description="Edge controller: chunk scheduling, geometric impedance control and safety at 1 kHz. "
        "Takes MotionChunks on …/policy/chunk, publishes RobotState (100 Hz), ControllerStatus (10 Hz) "
        "and, with the in-process sim, its task status and camera frames. Backends: sim-inproc (the MuJoCo sim "
        "in this process), sim (compvla-sim over zenoh: run it with the same --clock; in realtime the controller "
        "reads the sim's 1 kHz …/sim/state), fr3 (a Franka FR3 or franky-sim's server through pylibfranka; the "
        "1 kHz loop runs in its own process, paced by the robot).",
        epilog="Examples: compvla-controller --backend sim-inproc --task erase --clock realtime | "
        "compvla-sim --clock lockstep & compvla-controller --backend sim --clock lockstep | "
        "compvla-controller --backend fr3 --robot-ip 172.16.0.2",
    )
    p.add_argument("--backend", choices=BACKENDS, default="sim-inproc", help="robot backend")
    p.add_argument("--task", default="erase", help="sim-inproc: task scene")
    p.add_argument("--seed", type=int, default=0, help="sim-inproc: scene randomisation seed")
    p.add_argument(
        "--clock",
        choices=CLOCKS,
        default="realtime",
        help="realtime: 1 kHz paced to wall time (fr3: paced by the robot); lockstep: sim-inproc and sim "
        "(with compvla-sim --clock lockstep), as fast as it computes",
    )
    p.add_argument("--cameras", default="front,side,wrist", help="sim-inproc: comma list of cameras ('' for none)")
    p.add_argument("--camera-hz", type=float, default=10.0, help="sim-inproc: camera rate (sim time)")
    p.add_argument(
        "--teleop",
        action="store_true",
        help="follow a teleop source's TeleopTargets on …/teleop/target (a leader arm or `compvla-recorder demos`) "
        "with slight compliance, instead of policy chunks; holds when targets stop",
    )
    p.add_argument(
        "--damping",
        choices=DAMPING_FORMS,
        default="critical",
        help="critical: D = 2 xi sqrt(Lambda K) with the arm's operational-space inertia (paper Sec. 3, xi = 1); "
        "unit-mass: c_i = 2 sqrt(k_i) (paper App. A.2), underdamped on the FR3",
    )
    p.add_argument("--no-coriolis", action="store_true", help="leave out the Coriolis/centrifugal compensation")
    p.add_argument("--feedforward", action="store_true", help="add the Lambda dV_d/dt feed-forward of Eq. (imp-law)")
    p.add_argument(
        "--no-energy-tank",
        action="store_true",
        help="execute every stiffness and displacement change unmetered (for comparison; the tank bounds the "
        "energy that learned k and d can inject)",
    )
    p.add_argument("--robot-ip", default="", help="fr3: the robot's (or franky-sim's) address")
    p.add_argument(
        "--enforce-realtime",
        action="store_true",
        help="fr3: libfranka RealtimeConfig.kEnforce (needs a realtime kernel); default kIgnore",
    )
    p.add_argument(
        "--sim-deadline-ms",
        type=float,
        default=None,
        help="sim: longest a tick waits on the network (default 20 lockstep, 3 realtime); later degrades to hold",
    )
    add_service_arguments(p)
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    log = setup_logging("controller", args.log_level, args.log_format)
    if args.backend == "fr3" and not args.robot_ip:
        print("compvla-controller: --backend fr3 needs --robot-ip", file=sys.stderr)
        return 2
    if args.backend == "fr3" and args.clock != "realtime":
        print("compvla-controller: --backend fr3 runs in realtime only (the robot is the clock)", file=sys.stderr)
        return 2
    from shared.service import ServiceRuntime

    from .gic import GICGains
    from .safety import SafetyLimits
    from .service import ControllerService
    from .teleop import TeleopGains

    gains = GICGains(damping=args.damping, coriolis=not args.no_coriolis, feedforward=args.feedforward)
    limits = SafetyLimits(energy_tank=not args.no_energy_tank)
    try:
        settings = settings_from_args(args)
        if args.backend == "fr3":
            from .fr3 import Fr3LoopConfig, Fr3Service

            with ServiceRuntime("controller", settings) as rt:
                teleop = TeleopGains() if args.teleop else None
                cfg = Fr3LoopConfig(
                    args.robot_ip, enforce_realtime=args.enforce_realtime, teleop=teleop, gains=gains, limits=limits
                )
                service = Fr3Service(cfg, rt)
                try:
                    service.run()
                finally:
                    service.close()
            return 0
        with ServiceRuntime("controller", settings) as rt:
            if args.backend == "sim":
                from .simzenoh import SimZenohBackend

                deadline = args.sim_deadline_ms * 1e-3 if args.sim_deadline_ms else None
                backend = SimZenohBackend(rt.session, rt.keys, clock=args.clock, deadline_s=deadline)
            else:
                from .backends import SimInprocBackend

                cameras = tuple(c.strip() for c in args.cameras.split(",") if c.strip())
                backend = SimInprocBackend(args.task, args.seed, camera_hz=args.camera_hz, cameras=cameras)
            teleop = TeleopGains() if args.teleop else None
            service = ControllerService(backend, rt, clock=args.clock, teleop=teleop, gains=gains, limits=limits)
            try:
                service.run()
            finally:
                service.close()
    except (ConfigError, ValueError, RuntimeError) as exc:
        return refuse("compvla-controller", exc, log)
    return 0


if __name__ == "__main__":
    sys.exit(main())
