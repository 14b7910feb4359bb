"""lumbarload phantom package."""
