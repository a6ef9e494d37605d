"""ptv package (under construction)."""
