"""Stage names, the stage timer and ``PatientFailure``: how a stage of a patient run is timed and how its
failure is reported (``pipeline.run`` and ``pipeline.generic``'s callers share them)."""

from __future__ import annotations

import contextlib
import time
from collections.abc import Callable, Iterator

from lumbarload.landmarks.errors import BadInputError

Progress = Callable[[str], None]

STAGES: tuple[str, ...] = ("load_inputs", "landmarks", "masses", "model", "load_cases", "write")
#: Error families a stage may raise that are turned into ``PatientFailure`` (never a bare ``Exception``).
STAGE_ERRORS: tuple[type[BaseException], ...] = (
    BadInputError,
    ValueError,
    ArithmeticError,
    LookupError,
    RuntimeError,
    OSError,
)


class PatientFailure(Exception):  # noqa: N818 (name fixed by the cohorts contract)
    """A patient run stopped in ``stage``; ``exit_code`` 2 for bad input, else 1."""

    def __init__(self, stage: str, error_class: str, message: str, exit_code: int = 1) -> None:
        self.stage = stage
        self.error_class = error_class
        self.message = message
        self.exit_code = exit_code
        super().__init__(f"stage {stage}: {error_class}: {message}")


class StageTimings(dict):
    """Wall seconds per stage (the dict itself) and CPU seconds per stage (``cpu_s``), summed over entries."""

    def __init__(self) -> None:
        super().__init__()
        self.cpu_s: dict[str, float] = {}


@contextlib.contextmanager
def stage(name: str, timings: dict[str, float], progress: Progress | None, what: str) -> Iterator[None]:
    """Run a stage: failures become ``PatientFailure(name)``; wall (and CPU, for ``StageTimings``) time added."""
    if progress is not None:
        progress(f"[{name}] {what}")
    t0 = time.perf_counter()
    c0 = time.process_time()
    try:
        yield
    except PatientFailure:
        raise
    except BadInputError as exc:
        raise PatientFailure(name, type(exc).__name__, str(exc), exit_code=exc.exit_code) from exc
    except STAGE_ERRORS as exc:
        raise PatientFailure(name, type(exc).__name__, str(exc), exit_code=1) from exc
    finally:
        timings[name] = timings.get(name, 0.0) + time.perf_counter() - t0
        cpu = getattr(timings, "cpu_s", None)
        if cpu is not None:
            cpu[name] = cpu.get(name, 0.0) + time.process_time() - c0
