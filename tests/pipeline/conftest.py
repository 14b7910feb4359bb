"""Session-scoped phantom patients for the end-to-end tests (3 mm voxels to stay within the time budget).

Each fixture generates a deterministic phantom (``phantom.generate_phantom``, seeded by its params), writes
it in all three mask conventions and runs ``run_patient`` once; tests read the written CSVs.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import pytest

#: Coarse voxels for the default test run (the phantom default is 1.5 mm).
TEST_VOXEL_MM = 3.0
#: Cases the symmetric phantom runs: the issue's trends plus the validation set.
E2E_CASES = (
    "standing,flexion_10,flexion_20,flexion_30,standing_20kg_20cm,standing_20kg_55cm,arms_elevated,"
    "lateral_bending_20,standing_flexed_40,lifting_20kg_round_back"
)


@dataclass(frozen=True)
class RunFixture:
    files: object  # phantom.PhantomFiles
    out_dir: Path
    result: object  # pipeline.run.PatientResult

    def loads(self):
        from pipeline.outputs import read_table

        return read_table(self.out_dir / "loads.csv")


def write_test_phantom(root: Path, **changes):
    import phantom

    params = phantom.default_params().replace(voxel_size_mm=(TEST_VOXEL_MM,) * 3, **changes)
    return phantom.write_phantom(phantom.generate_phantom(params), root)


def run_fixture(files, out_dir: Path, *, patient_id: str, convention: str = "verse", subregions: bool = True,
                **options) -> RunFixture:
    from pipeline.run import PatientInputs, RunOptions, _inputs_from_phantom_files, run_patient

    inputs = _inputs_from_phantom_files(files, patient_id, convention=convention)
    if not subregions:
        inputs = PatientInputs(**{**inputs.__dict__, "subregions": None})
    result = run_patient(inputs, out_dir, options=RunOptions(**options))
    return RunFixture(files, out_dir, result)


@pytest.fixture(scope="session")
def symmetric_phantom(tmp_path_factory):
    return write_test_phantom(tmp_path_factory.mktemp("sym") / "input")


@pytest.fixture(scope="session")
def symmetric_run(symmetric_phantom, tmp_path_factory) -> RunFixture:
    """70 kg symmetric phantom, the issue's cases, figures on."""
    out = tmp_path_factory.mktemp("sym_run") / "patient"
    return run_fixture(symmetric_phantom, out, patient_id="sym", load_cases=E2E_CASES, figures=True)


@pytest.fixture(scope="session")
def scoliotic_phantom(tmp_path_factory):
    return write_test_phantom(tmp_path_factory.mktemp("scol") / "input", cobb_deg=25.0)


@pytest.fixture(scope="session")
def scoliotic_run(scoliotic_phantom, tmp_path_factory) -> RunFixture:
    out = tmp_path_factory.mktemp("scol_run") / "patient"
    return run_fixture(scoliotic_phantom, out, patient_id="scol", load_cases="standing", figures=False)
