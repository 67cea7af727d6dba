"""compvla-gateway: FastAPI gateway, a REST call with a task instruction starts an episode."""

from __future__ import annotations

import argparse
import contextlib
import sys
import threading

from shared.logs import add_logging_arguments, setup_logging
from shared.session import ConfigError, add_zenoh_arguments, settings_from_args


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="compvla-gateway",
        description="REST gateway: POST /episodes {task, instruction, seed} starts an episode (a TaskCommand on "
        "…/task/command); GET /episodes/{id} follows its TaskStatus; GET /health lists live services. "
        "OpenAPI docs at /docs.",
        epilog='example: curl -X POST localhost:8080/episodes -H "content-type: application/json" '
        '-d \'{"task": "erase", "instruction": "erase the whiteboard"}\'',
    )
    p.add_argument("--host", default="127.0.0.1", help="HTTP bind address (0.0.0.0 to serve the lab network)")
    p.add_argument("--http-port", type=int, default=8080, help="HTTP port")
    add_zenoh_arguments(p)
    add_logging_arguments(p)
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    log = setup_logging("gateway", args.log_level, args.log_format)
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
        with ServiceRuntime("gateway", settings_from_args(args)) as rt:
            gateway = Gateway(rt.session, rt.keys)
            config = uvicorn.Config(
                create_app(gateway), host=args.host, port=args.http_port, log_level="warning", access_log=False
            )
            server = Server(config)
            threading.Thread(
                target=lambda: (rt.stop_event.wait(), setattr(server, "should_exit", True)), daemon=True
            ).start()
            rt.set_health("ok", http=f"{args.host}:{args.http_port}")
            log.info("serving", extra={"http": f"http://{args.host}:{args.http_port}"})
            server.run()
            gateway.close()
            if not rt.stop_event.is_set() and not server.started:
                raise OSError(f"cannot serve HTTP on {args.host}:{args.http_port}")
    except (ConfigError, OSError) as exc:
        print(f"compvla-gateway: {exc}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
