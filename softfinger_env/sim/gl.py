"""Headless OpenGL selection, done before MuJoCo is imported.

With ``MUJOCO_GL`` unset and no display, MuJoCo would try GLFW and fail; we pick
EGL instead (Mesa's llvmpipe on a machine without a GPU). On llvmpipe, rendering in
the calling thread (``LP_NUM_THREADS=0``) is as fast as the threaded rasteriser for
images this small and does not fight other environments for cores; users may set
either variable themselves to override.
"""

from __future__ import annotations

import os
import sys

GL_PACKAGES_HINT = (
    "No OpenGL context could be created for off-screen rendering. Install an EGL or "
    "OSMesa implementation, e.g. on Debian/Ubuntu `apt-get install libegl1 libgl1-mesa-dri` "
    "(EGL, MUJOCO_GL=egl) or `apt-get install libosmesa6` (MUJOCO_GL=osmesa); on a machine "
    "with a display, MUJOCO_GL=glfw."
)


def configure_headless_gl() -> str:
    """Choose MUJOCO_GL if the user has not; returns the backend in use."""
    if "mujoco" in sys.modules and "MUJOCO_GL" not in os.environ:
        # Too late to choose: MuJoCo read the variable when it was imported.
        return "default"
    has_display = bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))
    if "MUJOCO_GL" not in os.environ and not has_display and sys.platform.startswith("linux"):
        os.environ["MUJOCO_GL"] = "egl"
        os.environ.setdefault("PYOPENGL_PLATFORM", "egl")
    if os.environ.get("MUJOCO_GL") in ("egl", "osmesa"):
        # llvmpipe's render threads make a process that has rendered unsafe to fork: a
        # forked vector-env worker then hangs in EGL (measured: AsyncVectorEnv with
        # MUJOCO_GL=egl set by hand never returned from reset). Without them it forks fine.
        os.environ.setdefault("LP_NUM_THREADS", "0")
    return os.environ.get("MUJOCO_GL", "default")


def context_class() -> type:
    """The GLContext class to render with.

    MuJoCo fixes its backend when imported. If it was imported before softfinger_env
    with MUJOCO_GL unset on a machine without a display, its default (GLFW) cannot
    work here, so EGL is used directly instead.
    """
    import mujoco

    cls = mujoco.GLContext
    has_display = bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))
    if os.environ.get("MUJOCO_GL") is None and not has_display and "glfw" in getattr(cls, "__module__", ""):
        os.environ.setdefault("LP_NUM_THREADS", "0")
        from mujoco.egl import GLContext as cls  # type: ignore[no-redef]
    return cls


def release_current(gl: object) -> None:
    """Make no GL context current in the calling thread, so that the next `make_current`
    of `gl` may come from any thread. An EGL or GLFW context is current in one thread at
    a time: an environment that rendered in one thread and was then stepped in another
    got EGL_BAD_ACCESS from eglMakeCurrent. Measured on llvmpipe: no cost beside a
    1.7 ms render of the 224x115 view (not measured on a GPU's EGL). OSMesa and other
    backends are left as they are: their cross-thread use is untested here."""
    module = type(gl).__module__
    if module.endswith(".egl"):
        import mujoco.egl
        from OpenGL import EGL

        if mujoco.egl.EGL_DISPLAY is not None:
            EGL.eglMakeCurrent(mujoco.egl.EGL_DISPLAY, EGL.EGL_NO_SURFACE, EGL.EGL_NO_SURFACE, EGL.EGL_NO_CONTEXT)
    elif module.endswith(".glfw"):
        import glfw

        glfw.make_context_current(None)
