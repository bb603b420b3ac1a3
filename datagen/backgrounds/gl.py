"""pyrender, set up for off-screen rendering on EGL (no display needed)."""

from __future__ import annotations

import os

os.environ.setdefault("PYOPENGL_PLATFORM", "egl")

import cv2  # noqa: E402,F401  (loaded before pyrender, as the scenery module always did)
import numpy as np  # noqa: E402

if not hasattr(np, "infty"):  # pyrender 0.1.45 still uses the alias NumPy 2 removed
    np.infty = np.inf  # type: ignore[attr-defined]

import pyrender  # noqa: E402
import pyrender.light  # noqa: E402
import pyrender.renderer  # noqa: E402

# Shadow maps at 1024^2 instead of pyrender's fixed 2048^2: on a software GL (llvmpipe, the CI
# machine) the 2048 shadow pass costs as much as the whole frame; 1024 still resolves the toys'
# and furniture's shadows on the table. Both modules copied the constant at import.
pyrender.light.SHADOW_TEX_SZ = pyrender.renderer.SHADOW_TEX_SZ = 1024

__all__ = ["pyrender"]
