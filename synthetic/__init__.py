"""synthetic package (under construction)."""
