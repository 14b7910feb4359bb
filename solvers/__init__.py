"""lumbarload solvers package."""
