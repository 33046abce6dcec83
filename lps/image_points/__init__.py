"""image_points."""
