"""compvla: the umbrella command: topic monitor, the whole stack (up, run, demo) and evaluation (eval)."""

from __future__ import annotations

import argparse
import signal
import sys
import threading

from shared.logs import add_logging_arguments, setup_logging
from shared.session import ConfigError, add_service_arguments, session_scope, settings_from_args


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="compvla", description="CompVLA runtime: monitor topics, run the stack.")
    sub = p.add_subparsers(dest="command", required=True, metavar="COMMAND")

    topics = sub.add_parser("topics", help="look at live services and keys (like ros2 topic)")
    tsub = topics.add_subparsers(dest="topics_command", required=True, metavar="SUBCOMMAND")
    t_list = tsub.add_parser("list", help="live services (liveliness) and keys that carry data")
    t_list.add_argument("--window", type=float, default=1.0, metavar="S", help="listen this long for data (s)")
    t_list.add_argument("--json", action="store_true", help="one JSON object instead of a table")
    t_echo = tsub.add_parser("echo", help="print decoded messages of a key (arrays summarised)")
    t_echo.add_argument("key", help="key, relative to the prefix (robot/state) or whole; wildcards allowed")
    t_echo.add_argument("--count", "-n", type=int, default=0, help="stop after N messages (default: run until Ctrl-C)")
    t_echo.add_argument("--timeout", type=float, default=None, metavar="S", help="give up after S seconds")
    t_echo.add_argument("--raw", action="store_true", help="print the payload bytes as hex, undecoded")
    t_echo.add_argument("--full", action="store_true", help="print arrays in full")
    t_hz = tsub.add_parser("hz", help="rate, jitter and bandwidth of a key over a window")
    t_hz.add_argument("key")
    t_hz.add_argument("--window", type=float, default=5.0, metavar="S", help="statistics window (s)")
    t_hz.add_argument("--duration", type=float, default=None, metavar="S", help="stop after S seconds")
    t_hz.add_argument("--json", action="store_true", help="print one JSON object of the final window and exit")
    for sp in (t_list, t_echo, t_hz):
        add_service_arguments(sp)

    up = sub.add_parser("up", help="launch the whole stack on this machine: controller (sim), policy, gateway")
    up.add_argument("--task", default="erase", help="the sim scene the controller starts with")
    up.add_argument("--policy", default="scripted", help="policy spec for compvla-policy serve (scripted, compvla:DIR)")
    up.add_argument("--http-port", type=int, default=8080, help="the gateway's HTTP port")
    up.add_argument("--cameras", default="front,side,wrist", help="cameras the sim publishes ('' for none)")
    up.add_argument("--record", metavar="DIR", help="also run the recorder, writing episodes to DIR")
    add_service_arguments(up)
    run = sub.add_parser("run", help="run one task through the gateway (REST) and follow it to its outcome")
    run.add_argument("instruction", nargs="?", default="", help="language instruction (default: the task's own)")
    run.add_argument("--task", required=True, help="task name (erase, pivot, cup_dispense, pick_place)")
    run.add_argument("--seed", type=int, default=None, help="scene seed (sim)")
    run.add_argument("--gateway", default="http://127.0.0.1:8080", help="gateway URL")
    run.add_argument("--token", default=None, help="bearer token (default: $COMPVLA_GATEWAY_TOKEN)")
    run.add_argument("--max-duration", type=float, default=120.0, help="stop the task after this long (s)")
    ev = sub.add_parser(
        "eval",
        help="evaluate policies on the sim tasks in-process (lockstep): success table, JSON, profiles, plots",
        description="Run episodes of a policy on a sim task with the controller's code in one process, in "
        "lockstep at 1 kHz of sim time; print a table, and with --out write results.json, 10 Hz profiles and plots. "
        "--table runs the paper's Table 1 grid (tasks x the policies given) and its two ablations.",
    )
    from services.cli.eval import add_arguments as add_eval_arguments

    add_eval_arguments(ev)

    view = sub.add_parser(
        "view",
        help="see compliance in rerun: cameras, TCP path, reference, virtual target, stiffness ellipsoid, wrench",
        description="Live from zenoh, a recorded MCAP episode (--mcap) or a LeRobot dataset with its labels "
        "(--dataset): the three cameras, the TCP path, the current chunk's reference poses, the virtual target, "
        "the stiffness as an ellipsoid at the TCP in its compliance frame, the measured wrench as an arrow, and "
        "k, d, force (and the energy tank when the controller reports it) over time. --save FILE writes an .rrd "
        "(open it with `rerun FILE`), --web serves rerun's web viewer, otherwise the native viewer is spawned.",
    )
    from services.viewer.cli import add_arguments as add_view_arguments

    add_view_arguments(view)
    add_logging_arguments(view)

    demo = sub.add_parser("demo", help="one erase episode end to end: compvla up, then compvla run (scripted policy)")
    demo.add_argument("--seconds", type=float, default=60.0, help="stop the task after this long")
    add_service_arguments(demo)
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    if args.command == "run":
        from services.cli.run import GatewayClient, run_task, token_from_env

        stop = threading.Event()
        signal.signal(signal.SIGINT, lambda *_: stop.set())
        client = GatewayClient(args.gateway, args.token or token_from_env())
        return run_task(client, args.instruction, args.task, args.seed, args.max_duration, stop)
    if args.command == "eval":
        from services.cli.eval import run_eval

        args.argv = ["compvla", *(sys.argv[1:] if argv is None else argv)]
        return run_eval(args)
    setup_logging("compvla", args.log_level, args.log_format)
    try:
        settings = settings_from_args(args)
        stop = threading.Event()
        if threading.current_thread() is threading.main_thread():
            for sig in (signal.SIGINT, signal.SIGTERM):
                signal.signal(sig, lambda *_: stop.set())
        if args.command == "demo":
            from services.cli.demo import run_demo

            return run_demo(settings, args.seconds, stop)
        if args.command == "view":
            from services.viewer.cli import run_view

            return run_view(args, stop)
        if args.command == "up":
            from services.cli.up import run_up

            return run_up(settings, args.task, args.policy, args.http_port, args.cameras, args.record, stop)
        from services.cli import topics

        with session_scope(settings) as session:
            keys = settings.keys
            if args.topics_command == "list":
                return topics.cmd_list(session, keys, args.window, args.json)
            key = keys.resolve(args.key)
            if args.topics_command == "echo":
                return topics.cmd_echo(session, key, args.count, args.timeout, args.raw, args.full, stop)
            return topics.cmd_hz(session, key, args.window, args.duration, args.json, stop)
    except (ConfigError, ValueError) as exc:
        print(f"compvla: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
