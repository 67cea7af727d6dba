"""compvla-gateway: FastAPI gateway: task instructions over REST, task lifecycle, service health."""

from __future__ import annotations

import sys

from shared.service import not_available


def main(argv: list[str] | None = None) -> int:
    return not_available(
        "compvla-gateway",
        "FastAPI gateway: task instructions over REST, task lifecycle, service health.",
        issue=7,
        argv=argv,
    )


if __name__ == "__main__":
    sys.exit(main())
