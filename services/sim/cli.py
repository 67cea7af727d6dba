"""compvla-sim: MuJoCo FR3 with gripper, wrist F/T sensor, three cameras and the paper's tasks."""

from __future__ import annotations

import sys

from shared.service import not_available


def main(argv: list[str] | None = None) -> int:
    return not_available(
        "compvla-sim",
        "MuJoCo FR3 with gripper, wrist F/T sensor, three cameras and the paper's tasks.",
        issue=3,
        argv=argv,
    )


if __name__ == "__main__":
    sys.exit(main())
