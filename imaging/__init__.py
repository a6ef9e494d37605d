"""imaging package (under construction)."""
