"""The project's shared vocabulary: errors, atomic files, seeded randomness, logging, the params
reader's value specs, the board, the block classes, the arm's figures and the per-block noise.
Imports nothing else of the project; model/ depends on this package alone."""
