"""``python -m bench [NAME ...] [--quick]``: run benchmarks, each in its own process, write JSON results."""

from __future__ import annotations

import argparse
import subprocess
import sys
from pathlib import Path

HERE = Path(__file__).parent


def _available() -> list[str]:
    return sorted(p.stem.removeprefix("bench_") for p in HERE.glob("bench_*.py"))


def main(argv: list[str] | None = None) -> int:
    """Run the named (default: all) benchmarks in fresh processes so memory peaks are per benchmark."""
    parser = argparse.ArgumentParser(prog="python -m bench")
    parser.add_argument("names", nargs="*", help=f"benchmarks to run (default all: {', '.join(_available())})")
    parser.add_argument("--quick", action="store_true", help="fewer repeats and smaller sizes")
    args = parser.parse_args(argv)
    names = args.names or _available()
    failed = []
    for name in names:
        print(f"== bench {name}", flush=True)
        cmd = [sys.executable, "-m", "bench.runone", name] + (["--quick"] if args.quick else [])
        if subprocess.call(cmd, cwd=HERE.parent) != 0:
            failed.append(name)
    if failed:
        print(f"failed benchmarks: {', '.join(failed)}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
