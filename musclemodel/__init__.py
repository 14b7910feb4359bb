"""lumbarload musclemodel package."""
