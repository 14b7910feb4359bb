"""Names of the muscle-force criteria a run may use (``RunOptions.criterion``, ``--criterion``).

``pipeline.mechanics`` builds each from the ``solvers.Criterion`` constructor of the same name: sum of cubed
stresses, sum of squared stresses, min-max activation. A module of its own, light to import, for the parsers
of ``run`` and ``cohort``.
"""

CRITERIA: tuple[str, ...] = ("cubic", "squares", "minmax")
DEFAULT_CRITERION = "cubic"
CRITERION_HELP = ("muscle-force criterion of the static optimisation: cubic = sum (F/PCSA)^3 (Lerchl 2022, "
                  "default), squares = sum (F/PCSA)^2, minmax = least maximal activation")
