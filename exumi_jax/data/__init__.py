"""Episode schema, dataset store, tactile processing, synthetic play data."""
