"""lumbarload diagnosis package."""
