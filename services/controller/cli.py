"""compvla-controller: Edge controller: chunk scheduling, geometric impedance control and safety at 1 kHz."""

from __future__ import annotations

import sys

from shared.service import not_available


def main(argv: list[str] | None = None) -> int:
    return not_available(
        "compvla-controller",
        "Edge controller: chunk scheduling, geometric impedance control and safety at 1 kHz.",
        issue=4,
        argv=argv,
    )


if __name__ == "__main__":
    sys.exit(main())
