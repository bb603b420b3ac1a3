"""Seeded randomness: every random stream derives from the params' seed and named keys alone."""

from __future__ import annotations

import hashlib

import numpy as np


def rng_for(seed: int, *keys: object) -> np.random.Generator:
    """A generator that depends only on `seed` and `keys` (e.g. a purpose and a sample id).

    The keys are hashed with SHA-256, so the stream is stable across processes and Python
    versions (unlike `hash()`), and independent of the order in which samples are processed.
    """
    text = "\x1f".join([str(int(seed)), *map(str, keys)])
    digest = hashlib.sha256(text.encode()).digest()
    words = np.frombuffer(digest, dtype=np.uint32)
    return np.random.Generator(np.random.PCG64(np.random.SeedSequence(words.tolist())))
