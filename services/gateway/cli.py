"""compvla-gateway: FastAPI gateway, a REST call with a task instruction starts an episode."""

from __future__ import annotations

import argparse
import contextlib
import os
import sys
import threading
from pathlib import Path

from services.gateway.defaults import MAX_TASKS, POST_BURST, POST_RATE_PER_S
from shared.logs import refuse, setup_logging
from shared.messages import TASK_ACK_TIMEOUT_S
from shared.session import ConfigError, add_service_arguments, settings_from_args

TOKEN_ENV = "COMPVLA_GATEWAY_TOKEN"


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="compvla-gateway",
        description="REST gateway: POST /v1/tasks {instruction, task, robot, max_duration_s} starts an episode "
        "(a TaskCommand on …/task/command); GET /v1/tasks/{id} follows it; GET /v1/health lists live services. "
        f"Requests need 'Authorization: Bearer <token>', the token from --token-file or ${TOKEN_ENV}. "
        "OpenAPI docs at /docs.",
        epilog='example: curl -X POST localhost:8080/v1/tasks -H "Authorization: Bearer $TOKEN" '
        '-H "content-type: application/json" -d \'{"task": "erase", "instruction": "erase the whiteboard"}\'',
    )
    p.add_argument("--host", default="127.0.0.1", help="HTTP bind address (0.0.0.0 to serve the lab network)")
    p.add_argument("--http-port", type=int, default=8080, help="HTTP port")
    p.add_argument("--token-file", type=Path, help=f"file holding the bearer token (else ${TOKEN_ENV})")
    p.add_argument("--insecure", action="store_true", help="serve without a token (loopback tests only)")
    p.add_argument(
        "--robots",
        default="",
        help="comma list of robots served besides --robot (robots with a live controller are served too)",
    )
    p.add_argument(
        "--ack-timeout",
        type=float,
        default=TASK_ACK_TIMEOUT_S,
        metavar="S",
        help="a started task that its controller (scene) and policy do not acknowledge within S seconds fails",
    )
    p.add_argument("--post-rate", type=float, default=POST_RATE_PER_S, help="POSTs a second per token (average)")
    p.add_argument("--post-burst", type=int, default=POST_BURST, help="POSTs per token in a burst")
    p.add_argument("--max-tasks", type=int, default=MAX_TASKS, help="tasks kept in the table (oldest finished go)")
    add_service_arguments(p)
    return p


def read_token(args: argparse.Namespace) -> str | None:
    if args.token_file is not None:
        try:
            token = args.token_file.read_text().strip()
        except OSError as exc:
            raise ConfigError(f"cannot read the token file: {exc}") from None
    else:
        token = os.environ.get(TOKEN_ENV, "").strip()
    if not token and not args.insecure:
        raise ConfigError(f"no bearer token: give --token-file or set ${TOKEN_ENV} (or --insecure)")
    return token or None


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    log = setup_logging("gateway", args.log_level, args.log_format)
    try:
        token = read_token(args)
    except ConfigError as exc:
        return refuse("compvla-gateway", exc)
    if not (args.ack_timeout > 0 and args.post_rate > 0 and args.post_burst >= 1 and args.max_tasks >= 1):
        print(
            "compvla-gateway: --ack-timeout and --post-rate must be > 0, --post-burst and --max-tasks >= 1",
            file=sys.stderr,
        )
        return 2
    import uvicorn

    from services.gateway.app import Gateway, create_app
    from shared.service import ServiceRuntime

    class Server(uvicorn.Server):
        # The service runtime owns SIGINT/SIGTERM (uvicorn would re-raise them after its
        # shutdown and end the process before the zenoh session is closed).
        @contextlib.contextmanager
        def capture_signals(self):
            yield

    try:
        settings = settings_from_args(args)
        with ServiceRuntime("gateway", settings) as rt:
            gateway = Gateway(
                rt.session,
                settings,
                robots=tuple(r for r in args.robots.split(",") if r),
                ack_timeout_s=args.ack_timeout,
                max_tasks=args.max_tasks,
                post_rate_per_s=args.post_rate,
                post_burst=args.post_burst,
            )
            config = uvicorn.Config(
                create_app(gateway, token), host=args.host, port=args.http_port, log_level="warning", access_log=False
            )
            server = Server(config)
            threading.Thread(
                target=lambda: (rt.stop_event.wait(), setattr(server, "should_exit", True)), daemon=True
            ).start()
            rt.set_health("ok", http=f"{args.host}:{args.http_port}", auth=token is not None)
            log.info("serving", extra={"http": f"http://{args.host}:{args.http_port}", "auth": token is not None})
            server.run()
            gateway.close()
            if not rt.stop_event.is_set() and not server.started:
                raise OSError(f"cannot serve HTTP on {args.host}:{args.http_port}")
    except (ConfigError, OSError, ValueError) as exc:
        return refuse("compvla-gateway", exc)
    return 0


if __name__ == "__main__":
    sys.exit(main())
