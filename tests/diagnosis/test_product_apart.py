"""The diagnosis product stands without its validation harness: ``diagnose`` never loads the blind check."""

import subprocess
import sys

import pytest

#: Every module ``lumbarload diagnose`` runs through (its handler's imports), the shared uncertainty pool included.
DIAGNOSE_MODULES = ("lumbarload.diagnosis.commands", "lumbarload.diagnosis.diagnose",
                    "lumbarload.diagnosis.uncertainty", "lumbarload.diagnosis.attribution", "lumbarload.diagnosis.effects")


@pytest.mark.evidence("contract")
def test_diagnose_imports_no_blindcheck_module():
    """In a fresh interpreter the diagnose modules load, and no ``lumbarload.blindcheck`` module comes with them."""
    code = ("import sys\n" + "".join(f"import {m}\n" for m in DIAGNOSE_MODULES)
            + "print(sorted(m for m in sys.modules if m.startswith('lumbarload.')))\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True, timeout=300).stdout
    loaded = eval(out.strip().splitlines()[-1])  # the printed list
    assert set(DIAGNOSE_MODULES) <= set(loaded)
    assert [m for m in loaded if m == "lumbarload.blindcheck" or m.startswith("lumbarload.blindcheck.")] == []
