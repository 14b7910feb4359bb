"""The diagnosis's input error (its own module: effects, attribution and diagnose all raise it)."""

from __future__ import annotations

from lumbarload.landmarks.errors import BadInputError


class DiagnosisError(BadInputError):
    """A diagnosis that cannot be computed from these inputs."""
