"""Run one benchmark module in this process and write its JSON (used by ``python -m bench``)."""

from __future__ import annotations

import importlib
import json
import sys

from bench.harness import write_result


def main() -> int:
    """``python -m bench.runone NAME [--quick]``."""
    name = sys.argv[1]
    quick = "--quick" in sys.argv[2:]
    module = importlib.import_module(f"bench.bench_{name}")
    results = module.run(quick=quick)
    path = write_result(name, results)
    print(json.dumps(results, indent=2, default=float))
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
