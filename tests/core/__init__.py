"""Unit tests of core/: errors, atomic files, seeded randomness, the params reader."""
