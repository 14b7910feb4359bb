"""Shared 3 mm reference subject for the diagnosis tests (built once per session)."""

import pytest


@pytest.fixture(scope="session")
def blind_dir(tmp_path_factory):
    return tmp_path_factory.mktemp("diag_blind")


@pytest.fixture(scope="session")
def reference_variant(blind_dir):
    from lumbarload.diagnosis.blindcheck import blind_cases, blind_options, build_subject
    from lumbarload.diagnosis.model import Variant

    # the effects' physical directions are checked on the shallow set with prescribed kinematics (faster)
    options = blind_options("shallow")
    pm = build_subject(-1, blind_dir / "subjects", voxel_mm=3.0, options=options)
    return Variant(pm, blind_cases("shallow"), options)
