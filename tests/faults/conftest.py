"""Session fixtures of the fault tests: one small phantom patient (3 mm voxels), written once.

``faults_phantom`` is the default 70 kg phantom at 3 mm in every mask convention; ``patient_model`` is
its ``pipeline.run.PatientModel`` (images, landmarks, masses, model) built once, for tests of the
load-case and write layers that monkeypatch ``pipeline.run.build_patient_model`` to skip the image stages.
"""

from __future__ import annotations

import pytest

#: Voxel edge of the fault-test phantom (coarse to stay within the time budget).
FAULT_VOXEL_MM = 3.0


@pytest.fixture(scope="session")
def faults_phantom(tmp_path_factory):
    """The default phantom at 3 mm written to disk (``phantom.PhantomFiles``)."""
    from lumbarload import phantom

    params = phantom.default_params().replace(voxel_size_mm=(FAULT_VOXEL_MM,) * 3)
    return phantom.write_phantom(phantom.generate_phantom(params), tmp_path_factory.mktemp("faults_phantom"))


@pytest.fixture(scope="session")
def patient_inputs(faults_phantom):
    """``PatientInputs`` of the fault phantom (VerSe masks, subregions, record)."""
    from lumbarload.pipeline.inputs import inputs_from_phantom_files

    return inputs_from_phantom_files(faults_phantom, "faults")


@pytest.fixture(scope="session")
def patient_model(patient_inputs):
    """The phantom's ``PatientModel``, built once per session."""
    from lumbarload.pipeline.run import RunOptions, build_patient_model

    return build_patient_model(patient_inputs, RunOptions(figures=False), timings={})
