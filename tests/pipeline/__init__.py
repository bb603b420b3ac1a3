"""End-to-end tests through DVC (the CI subset, incremental reruns, git), byte-for-byte reruns,
each stage's deps against its imports, the layering, and every stage's messages on bad input."""
