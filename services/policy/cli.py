"""compvla-policy: CompVLA policy: training and the streaming inference service."""

from __future__ import annotations

import sys

from shared.service import not_available


def main(argv: list[str] | None = None) -> int:
    return not_available(
        "compvla-policy", "CompVLA policy: training and the streaming inference service.", issue=6, argv=argv
    )


if __name__ == "__main__":
    sys.exit(main())
