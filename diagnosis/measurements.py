"""The measurements file a diagnosis compares the model with (format: docs/diagnosis.md): reading, validation
and the bundled in-vivo data (``BUNDLED_FILE``, derived from ``pipeline/data/invivo_reference.csv`` by
``tools/derive_invivo_measurements.py``)."""

from __future__ import annotations

import io
import math
from collections.abc import Collection, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd

from lumbarload.landmarks.errors import BadInputError
from lumbarload.landmarks.labels import LUMBAR_JOINTS
from lumbarload.landmarks.textio import read_text

MEASUREMENT_COLUMNS: tuple[str, ...] = ("subject_id", "load_case", "level", "quantity", "value", "sd",
                                        "normalisation", "source")
QUANTITIES: tuple[str, ...] = ("compression_N", "ap_shear_N", "lateral_shear_N", "idp_MPa", "implant_force_N",
                               "ratio_to_standing")
#: Optional columns kept when present.
OPTIONAL_COLUMNS: tuple[str, ...] = ("study_id",)
ACTIVATION_PREFIX = "activation:"
NORMALISATIONS: tuple[str, ...] = ("absolute", "standing")
STANDING_CASE = "standing"
ALL_LEVELS = "all"
#: The text columns every row must fill, with the fix ``validate_table`` prints for a blank cell (a blank value or sd
#: is refused as not a finite number).
FILL_FIX: dict[str, str] = {
    "subject_id": "name the subject (one name for all rows of one person)",
    "load_case": "name the load case (a catalogue case: lumbarload loadcases)",
    "level": f"give the joint ({', '.join(LUMBAR_JOINTS)}) or 'all' for activations",
    "quantity": f"use one of {', '.join(QUANTITIES)} or activation:<group>",
    "normalisation": f"write one of {', '.join(NORMALISATIONS)}",
    "source": "say where the row comes from (study and figure or table, or e.g. 'own lab 2026'): the source is "
              "part of the row's identity and is shown in the report",
}
#: Columns that name one measurement: two rows agreeing on all of them are refused (``validate_table``); the
#: optional ``study_id`` joins the key when the table has it.
REPEAT_KEY: tuple[str, ...] = ("subject_id", "load_case", "level", "quantity", "normalisation", "source")
BUNDLED_FILE: Path = Path(__file__).parent / "data" / "invivo_measurements.csv"


class MeasurementError(BadInputError):
    """A measurements file or row the diagnosis refuses."""


class DiagnosisError(BadInputError):
    """A diagnosis that cannot be computed from these inputs."""


@dataclass(frozen=True, eq=False)
class Measurements:
    """A validated measurements table (pandas, ``MEASUREMENT_COLUMNS``); ``lines``: the file line of each row
    (empty: not read from a file, rows counted from line 2)."""

    table: object
    origin: str = "<memory>"
    lines: tuple[int, ...] = ()

    def row_source(self, i: int) -> str:
        """The error-message source of table row ``i``."""
        return f"{self.origin}: row {self.lines[i]}"

    def __len__(self) -> int:
        return len(self.table)


def study_keys(table) -> tuple[str, ...]:
    """Study key of each row of a measurements table: ``study_id`` if given and not blank, else ``subject_id``
    (a subject's rows share one spine and one measurement campaign: they are never independent studies)."""
    study_ids = table["study_id"] if "study_id" in table.columns else [None] * len(table)
    return tuple(str(subject) if is_blank(sid) else str(sid).strip()
                 for sid, subject in zip(study_ids, table["subject_id"], strict=True))


def is_blank(cell: object) -> bool:
    """A cell with nothing in it: None, NaN (pandas' empty cell) or text of spaces only."""
    return (cell is None or (isinstance(cell, float) and math.isnan(cell))
            or (isinstance(cell, str) and not cell.strip()))


def validate_table(df, origin: str = "<memory>", *, lines: Sequence[int] | None = None) -> Measurements:
    """The validated ``Measurements`` of ``df`` (docs/diagnosis.md); ``lines``: the file line of each row for the
    messages (default: header on line 1, rows from 2). Raises ``MeasurementError``."""
    missing = [c for c in MEASUREMENT_COLUMNS if c not in df.columns]
    if missing:
        raise MeasurementError(origin, f"missing column(s) {', '.join(missing)}", f"give the columns {', '.join(MEASUREMENT_COLUMNS)}")
    if len(df) == 0:
        raise MeasurementError(origin, "no measurement rows", "add at least one row")
    df = df.loc[:, list(MEASUREMENT_COLUMNS) + [c for c in OPTIONAL_COLUMNS if c in df.columns]].reset_index(drop=True)
    lines = tuple(range(2, len(df) + 2)) if lines is None else tuple(int(n) for n in lines)
    rows = []
    for line, r in zip(lines, df.itertuples(index=False), strict=True):
        src = f"{origin}: row {line}"
        for col, fix in FILL_FIX.items():
            if is_blank(getattr(r, col)):
                raise MeasurementError(src, f"{col} is blank", fix)
        q = str(r.quantity)
        if q not in QUANTITIES and not (q.startswith(ACTIVATION_PREFIX) and len(q) > len(ACTIVATION_PREFIX)):
            raise MeasurementError(src, f"quantity {q!r} unknown", f"use one of {', '.join(QUANTITIES)} or activation:<group>")
        if str(r.normalisation) not in NORMALISATIONS:
            raise MeasurementError(src, f"normalisation {r.normalisation!r} unknown", f"use one of {', '.join(NORMALISATIONS)}")
        try:
            v, s = float(r.value), float(r.sd)
        except (TypeError, ValueError):
            raise MeasurementError(src, f"value {r.value!r} / sd {r.sd!r} not numbers", "write numbers") from None
        if not math.isfinite(v):
            raise MeasurementError(src, f"value {r.value!r} is not finite", "give a finite value")
        if not (math.isfinite(s) and s > 0):
            raise MeasurementError(src, f"sd {r.sd!r} must be a positive number", "give the measurement's standard deviation")
        if q == "ratio_to_standing" and r.normalisation != "standing":
            raise MeasurementError(src, "ratio_to_standing rows must have normalisation 'standing'", "write standing")
        level = str(r.level).strip().replace("-", "_").replace("/", "_")
        if level != ALL_LEVELS and level not in LUMBAR_JOINTS:
            raise MeasurementError(src, f"level {r.level!r} is not a lumbar joint",
                                   f"use one of {', '.join(LUMBAR_JOINTS)} or 'all'")
        if q.startswith(ACTIVATION_PREFIX) and level != ALL_LEVELS:
            raise MeasurementError(src, f"{q} at level {level}: the model's activations are per muscle group over the "
                                   "whole trunk, not per joint", f"write level '{ALL_LEVELS}' for activation rows")
        if not q.startswith(ACTIVATION_PREFIX) and level == ALL_LEVELS:
            raise MeasurementError(src, f"{q} at level '{ALL_LEVELS}': forces, pressures and ratios are per joint "
                                   f"('{ALL_LEVELS}' is for activations)", f"give the joint: one of {', '.join(LUMBAR_JOINTS)}")
        rows.append((level, v, s))
    levels, values, sds = zip(*rows, strict=True)
    df["level"], df["value"], df["sd"] = list(levels), np.array(values), np.array(sds)
    for col in ("subject_id", "load_case", "quantity", "normalisation", "source"):
        df[col] = df[col].astype(str)
    if "study_id" in df.columns:
        df["study_id"] = list(study_keys(df))
    _refuse_repeated_rows(df, origin, lines)
    norm = df[(df["normalisation"] == "standing") & (df["quantity"] != "ratio_to_standing")]
    for key, _ in norm.groupby(["subject_id", "level", "quantity"]):
        sel = (df["subject_id"] == key[0]) & (df["level"] == key[1]) & (df["quantity"] == key[2])
        ref = df[sel & (df["load_case"] == STANDING_CASE)]
        if ref.empty:
            raise MeasurementError(origin, f"{key[2]} at {key[1]} of {key[0]} is normalised to standing but has no standing row",
                                   "add the standing measurement or use normalisation 'absolute'")
        if (ref["value"] == 0).any():
            raise MeasurementError(origin, f"standing {key[2]} at {key[1]} of {key[0]} is 0: the rows normalised to it "
                                   "are undefined", "fix the standing row or use normalisation 'absolute'")
        readings = ref.drop_duplicates(["value", "sd"])
        if len(readings) > 1:  # diagnosis.model.observations would form every ratio with the first one
            (i, a), (j, b) = list(readings.iterrows())[:2]
            raise MeasurementError(
                f"{origin}: row {lines[j]}",
                f"a second standing reading of {key[2]} at {key[1]} of {key[0]} ({b['value']:g}, sd {b['sd']:g}; row "
                f"{lines[i]}: {a['value']:g}, sd {a['sd']:g}, source {a['source']!r}): the rows normalised to standing "
                "are divided by one standing reading, whatever their source",
                "combine the standing readings into one row (mean, sd), or give each study its own subject_id "
                "(its ratios are then formed with its own standing reading)")
    return Measurements(df, origin, lines)


def _refuse_repeated_rows(df, origin: str, lines: Sequence[int]) -> None:
    """Refuse the second of two rows with the same ``REPEAT_KEY`` (and ``study_id``), naming both file lines."""
    cols = list(REPEAT_KEY) + [c for c in OPTIONAL_COLUMNS if c in df.columns]
    first: dict[tuple, int] = {}
    for i, key in enumerate(zip(*(df[c] for c in cols), strict=True)):
        j = first.setdefault(key, i)
        if j == i:
            continue
        what = ", ".join(f"{c} {v!r}" for c, v in zip(cols, key, strict=True))
        v, s, v0, s0 = df["value"][i], df["sd"][i], df["value"][j], df["sd"][j]
        if (v, s) == (v0, s0):
            raise MeasurementError(f"{origin}: row {lines[i]}", f"repeats row {lines[j]} exactly ({what}, value {v:g}, "
                                   f"sd {s:g})", "delete one of the two rows, or, if they are two trials, combine them "
                                   "into one row (mean, sd)")
        raise MeasurementError(f"{origin}: row {lines[i]}", f"the measurement of row {lines[j]} ({what}) again, "
                               f"with another reading: value {v:g}, sd {s:g} (row {lines[j]}: {v0:g}, sd {s0:g})",
                               "combine repeated trials into one row (mean, sd) or give each study its own "
                               "source/subject_id")


def check_activation_groups(m: Measurements, groups: Collection[str]) -> None:
    """Refuse activation rows of a muscle group not in ``groups`` (the model's): it could never predict them."""
    valid = sorted(set(groups))
    for i, q in enumerate(m.table["quantity"]):
        if q.startswith(ACTIVATION_PREFIX) and q[len(ACTIVATION_PREFIX):] not in valid:
            raise MeasurementError(m.row_source(i), f"muscle group {q[len(ACTIVATION_PREFIX):]!r} of {q} is not a group "
                                   f"of the model", f"use one of {', '.join(ACTIVATION_PREFIX + g for g in valid)}")


def read_measurements(path: str | Path) -> Measurements:
    """Read and validate a measurements CSV (comment lines start with '#'; a '#' inside a field is data). A quoted
    field spanning several lines shifts the row numbers of the messages after it."""
    path = Path(path)
    try:
        text = read_text(path, what="measurements CSV")
    except FileNotFoundError:
        raise MeasurementError(str(path), "file not found", "give an existing measurements CSV") from None
    except IsADirectoryError:
        raise MeasurementError(str(path), "is a folder, not a CSV file", "give the measurements CSV file") from None
    except OSError as exc:
        raise MeasurementError(str(path), f"cannot read the file ({exc.strerror or exc})", "give a readable CSV") from None
    # without comment and blank lines, each kept with its file line; not splitlines: \u2028 etc. may be data
    kept = [(n, line) for n, line in enumerate(text.split("\n"), start=1)
            if line.strip() and not line.startswith("#")]
    body, numbers = "\n".join(line for _, line in kept) + "\n", tuple(n for n, _ in kept)
    try:
        df = pd.read_csv(io.StringIO(body), keep_default_na=False, na_values=[""])  # only an empty cell is blank
    except (pd.errors.ParserError, pd.errors.EmptyDataError) as exc:
        raise MeasurementError(str(path), f"cannot read the CSV ({exc})", "give a readable CSV with a header row") from None
    lines = numbers[1:1 + len(df)]
    return validate_table(df, str(path), lines=lines if len(lines) == len(df) else None)


def bundled_measurements() -> Measurements:
    """The bundled in-vivo measurements (``BUNDLED_FILE``)."""
    return read_measurements(BUNDLED_FILE)
