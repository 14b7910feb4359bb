"""Shared seeded instances for the solver tests."""

from __future__ import annotations

import numpy as np
import pytest

from lumbarload.solvers.synthetic import random_batch

SEED = 20240601


@pytest.fixture(scope="module")
def batch12():
    """20 feasible load cases, 210 fascicles, 12 rows (flexion + lateral bending at 6 joints)."""
    return random_batch(np.random.default_rng(SEED), n_fascicles=210, n_axes=2, n_cases=20)


@pytest.fixture(scope="module")
def batch18():
    """20 feasible load cases, 210 fascicles, 18 rows (with axial rotation)."""
    return random_batch(np.random.default_rng(SEED + 1), n_fascicles=210, n_axes=3, n_cases=20)
