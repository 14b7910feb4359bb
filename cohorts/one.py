"""``python -m lumbarload.cohorts.one MANIFEST PATIENT_ID --out DIR [...]``: one make target (same as ``lumbarload cohort-one``)."""

from __future__ import annotations

import sys
from collections.abc import Sequence

from lumbarload.cli import main as cli_main


def main(argv: Sequence[str] | None = None) -> int:
    """Run ``lumbarload cohort-one`` with ``argv``; returns its exit code."""
    return cli_main(["cohort-one", *(sys.argv[1:] if argv is None else argv)])


if __name__ == "__main__":
    sys.exit(main())
