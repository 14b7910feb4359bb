"""lumbarload landmarks package."""
