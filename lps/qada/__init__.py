"""qada."""
