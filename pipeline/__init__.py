"""lumbarload pipeline package."""
