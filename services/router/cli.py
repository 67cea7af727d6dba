"""compvla-router: a zenoh router run from Python (no zenohd binary is packaged)."""

from __future__ import annotations

import argparse
import sys

from shared.logs import refuse, setup_logging
from shared.service import ServiceRuntime
from shared.session import ConfigError, add_service_arguments, settings_from_args


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="compvla-router",
        description="Run a zenoh router that joins hosts (GPU host, edge host, recorder). "
        "Clients connect to it with --mode client --connect tcp/HOST:7447.",
        epilog="example: compvla-router --config deploy/zenoh/router.json5",
    )
    p.add_argument(
        "--config", dest="zenoh_config", metavar="FILE", help="router json5 config (deploy/zenoh/router.json5)"
    )
    add_service_arguments(p)
    p.set_defaults(mode="router")
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    log = setup_logging("router", args.log_level, args.log_format)
    try:
        settings = settings_from_args(args)
        if settings.mode != "router":
            raise ConfigError(f"compvla-router runs in router mode, not {settings.mode}")
        with ServiceRuntime("router", settings) as rt:
            rt.set_health("ok", listen=",".join(settings.listen) or "config")
            rt.stop_event.wait()
    except ConfigError as exc:
        return refuse("compvla-router", exc, log)
    return 0


if __name__ == "__main__":
    sys.exit(main())
