"""compvla-recorder: Teleoperated demonstrations to MCAP and LeRobot datasets with compliance labels."""

from __future__ import annotations

import sys

from shared.service import not_available


def main(argv: list[str] | None = None) -> int:
    return not_available(
        "compvla-recorder",
        "Teleoperated demonstrations to MCAP and LeRobot datasets with compliance labels.",
        issue=5,
        argv=argv,
    )


if __name__ == "__main__":
    sys.exit(main())
