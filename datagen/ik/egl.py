"""MuJoCo's EGL backend made importable before MuJoCo is imported (off-screen rendering of the
arm); imported first by the package, so every module here may import mujoco."""

from __future__ import annotations

import ctypes
import os


def _prepare_egl() -> bool:
    """Make MuJoCo's EGL backend importable; True if it is. It needs the EGLDeviceEXT type, which
    the PyOpenGL release pinned by pyrender (3.1.0) lacks; that type is an opaque pointer
    (EGL_EXT_device_base: `typedef void *EGLDeviceEXT`), so we supply it. Without this,
    `import mujoco` itself fails under MUJOCO_GL=egl."""
    os.environ.setdefault("PYOPENGL_PLATFORM", "egl")
    try:
        # OpenGL.GL.shaders first: imported after OpenGL.EGL, its extension check fails
        # (PyOpenGL 3.1.0: "startswith first arg must be bytes"), so pyrender could not be imported
        # after this module (tests/datagen/test_robot.py)
        import OpenGL.GL.shaders  # noqa: F401
        from OpenGL import EGL
    except ImportError:  # no PyOpenGL: no off-screen rendering; FK/IK are unaffected
        return False
    if not hasattr(EGL, "EGLDeviceEXT"):
        EGL.EGLDeviceEXT = ctypes.c_void_p
    return True


# Off-screen rendering through EGL (reports/ik.png), set up before MuJoCo's import reads MUJOCO_GL.
os.environ.setdefault("MUJOCO_GL", "egl")
if os.environ["MUJOCO_GL"] == "egl":
    _prepare_egl()
