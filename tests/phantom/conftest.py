"""Shared phantoms for the phantom tests: generated once per session (seeded, deterministic)."""

from __future__ import annotations

import pytest

from lumbarload.phantom import PhantomParams, generate_phantom, write_phantom

# ``default_phantom`` (the embedded default, once per session) comes from tests/conftest.py.


@pytest.fixture(scope="session")
def default_files(default_phantom, tmp_path_factory):
    """The default phantom written to disk."""
    return write_phantom(default_phantom, tmp_path_factory.mktemp("default_phantom"))


@pytest.fixture(scope="session")
def coarse_phantoms():
    """The same anatomy sampled in RAS, LPS and PIR at 3 mm and in RAS at 2 mm (lordosis 30, Cobb 12)."""
    base = PhantomParams(voxel_size_mm=(3.0, 3.0, 3.0), lordosis_deg=30.0, cobb_deg=12.0)
    return {
        "RAS3": generate_phantom(base),
        "LPS3": generate_phantom(base.replace(orientation="LPS")),
        "PIR3": generate_phantom(base.replace(orientation="PIR")),
        "RAS2": generate_phantom(base.replace(voxel_size_mm=(2.0, 2.0, 2.0))),
    }
