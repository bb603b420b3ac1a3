"""Off-screen pictures of the arm (reports/ik.png)."""

from __future__ import annotations

import os

import mujoco

from datagen.ik.egl import _prepare_egl


def renderer(model: mujoco.MjModel, height: int, width: int) -> mujoco.Renderer:
    """An off-screen mujoco.Renderer on EGL, also when MuJoCo was imported (elsewhere, before this
    module) without MUJOCO_GL=egl and so picked a windowed backend: the Renderer takes its context
    class from mujoco's gl_context module when it is built, so we point that at EGL."""
    from mujoco.rendering.classic import gl_context

    if (
        os.environ.get("MUJOCO_GL") == "egl"
        and getattr(gl_context, "GLContext", None) is not None
        and gl_context.GLContext.__module__ != "mujoco.egl"
        and _prepare_egl()
    ):
        from mujoco.egl import GLContext

        gl_context.GLContext = GLContext
    return mujoco.Renderer(model, height, width)
