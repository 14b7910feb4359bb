"""Fixtures shared across the test packages."""

from __future__ import annotations

import pytest


@pytest.fixture(scope="session")
def default_phantom():
    """The embedded default phantom (1.5 mm, RAS, abdomen), generated once per test session (deterministic)."""
    from lumbarload.phantom import default_params, generate_phantom

    return generate_phantom(default_params())
