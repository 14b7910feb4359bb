"""lumbarload cohorts package."""
