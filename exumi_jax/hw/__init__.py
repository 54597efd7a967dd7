"""Thin hardware layer: each device behind a small class a test can drive with a fake transport."""
