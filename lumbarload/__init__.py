"""lumbarload: patient-specific lumbar disc loads from CT and vertebra segmentations.

This package holds only the command-line shell; the work lives in the stage packages
``landmarks``, ``musclemodel``, ``solvers``, ``pipeline``, ``cohorts`` and ``diagnosis``.
"""

__version__ = "0.1.0"
