"""Can any muscle-force sharing of this model reach the in-vivo ratios? L4/L5 compression ranges per case.

Run from the repository root::

    .venv/bin/python tools/compression_bounds.py [--input DIR] [--level L4_L5]

``DIR`` is a folder written by ``lumbarload validate`` (``DIR/input``: the reference subject) or by
``lumbarload phantom``; without it the validation reference subject (default phantom scaled to the Wilke
volunteer) is written to a temporary folder. For every validation case (``pipeline/data/invivo_reference.csv``)
it prints the compression the default criterion predicts, the smallest and largest compression over every
force set that balances the case (``pipeline.mechanics.compression_ranges``: any criterion, any
co-contraction; least reserve for a case the muscles cannot carry), the same as % of the predicted standing
compression, the measured ratio, and the standing compression that would put the predicted ratio within
the 35% of the validation note (``predicted / (1.35 x measured)``) and on the measurement (``predicted /
measured``).

It prints, it does not write files; its numbers are the ones quoted in the issue-6 notes.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

from feasibility_margins import validation_subject  # same folder-input convention

from lumbarload.pipeline.mechanics import compression_ranges
from lumbarload.pipeline.run import RunOptions
from lumbarload.pipeline.validate import EXPLAIN_DEVIATION_PCT


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n", 1)[0])
    ap.add_argument("--input", type=Path, default=None, help="subject folder (ct.nii.gz, verse/, record.toml)")
    ap.add_argument("--level", default="L4_L5")
    args = ap.parse_args()
    pm, ref, cases = validation_subject(args.input)
    ranges = compression_ranges(pm, cases, RunOptions(), level=args.level)
    standing = next(r for r in ranges if r.load_case == "standing")
    print(f"{args.level} compression, N (and % of the predicted standing {standing.predicted_n:.0f} N)")
    print(f"{'case':26s} {'predicted':>15s} {'least possible':>16s} {'most possible':>16s} {'measured':>9s} "
          f"{'reserve L1':>10s} {'standing for <=35%':>19s} {'for 0%':>8s}")
    for r in ranges:
        meas = float(ref.get(r.load_case, float("nan")))

        def pct(v):
            return 100.0 * v / standing.predicted_n

        need35 = r.predicted_n / ((1.0 + EXPLAIN_DEVIATION_PCT / 100.0) * meas / 100.0)
        need0 = r.predicted_n / (meas / 100.0)
        print(f"{r.load_case:26s} {r.predicted_n:7.0f} ({pct(r.predicted_n):5.0f}%) {r.minimum_n:7.0f} "
              f"({pct(r.minimum_n):5.0f}%) {r.maximum_n:7.0f} ({pct(r.maximum_n):5.0f}%) {meas:8.0f}% "
              f"{r.reserve_l1_n_m:10.2f} {need35:17.0f} N {need0:6.0f} N")


if __name__ == "__main__":
    main()
