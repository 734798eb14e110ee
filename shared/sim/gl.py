"""Which OpenGL platform MuJoCo renders with: EGL (offscreen, no display needed) unless the user chose one.

MuJoCo reads `MUJOCO_GL` once, when `mujoco` is first imported, and its default (GLFW) needs a display: on
a headless host the first render fails with "an OpenGL platform library has not been loaded". So the
choice is made before that import, and a renderer that still cannot start says what to install.
"""

from __future__ import annotations

import logging
import os
import sys

log = logging.getLogger(__name__)

EGL_HINT = ("install EGL (Debian/Ubuntu: apt-get install libegl1 libgl1; in a container with an NVIDIA GPU, its "
            "runtime's EGL), or render on the CPU with OSMesa (apt-get install libosmesa6, then MUJOCO_GL=osmesa)")


def has_display() -> bool:
    return bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))


def choose_gl_backend() -> str:
    """Set `MUJOCO_GL=egl` when it is unset and there is no display (Linux); returns the backend in effect
    ("" = MuJoCo's default, GLFW). Must run before the first `import mujoco` to have an effect; later it
    only reports (and warns when the choice comes too late)."""
    chosen = os.environ.get("MUJOCO_GL", "").strip().lower()
    if chosen or not sys.platform.startswith("linux") or has_display():
        return chosen
    if "mujoco" in sys.modules:
        log.warning("mujoco was imported before a GL backend was chosen and there is no display: rendering "
                    "may fail; set MUJOCO_GL=egl")
        return chosen
    os.environ["MUJOCO_GL"] = "egl"
    os.environ.setdefault("PYOPENGL_PLATFORM", "egl")
    return "egl"


def import_mujoco():
    """`import mujoco` after choosing the backend; MuJoCo loads its GL platform library at import, so a
    missing one fails here, with the error of `renderer_error`."""
    choose_gl_backend()
    try:
        import mujoco
    except (ImportError, OSError, AttributeError, RuntimeError) as exc:
        raise renderer_error(exc) from exc
    return mujoco


def renderer_error(exc: BaseException) -> RuntimeError:
    """The error to raise when MuJoCo's renderer cannot start: the backend, the cause and what to install."""
    backend = os.environ.get("MUJOCO_GL", "") or "glfw (MuJoCo's default, which needs a display)"
    return RuntimeError(f"MuJoCo cannot render with MUJOCO_GL={backend}: {type(exc).__name__}: {exc}; "
                        f"{EGL_HINT}")
