"""model package (under construction)."""
