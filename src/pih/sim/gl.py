"""Choose a headless OpenGL backend before MuJoCo is imported.

MuJoCo's Python bindings read ``MUJOCO_GL`` once, when ``mujoco`` is first imported, and that
import fails outright when the named backend's library is missing. So this module runs from
``pih/__init__.py``, before MuJoCo: a user's own ``MUJOCO_GL`` is respected (and must agree
with ``PYOPENGL_PLATFORM`` when both are set); otherwise the user's ``PYOPENGL_PLATFORM`` (egl or
osmesa), else EGL (Mesa's software rasteriser on a CPU-only machine) when ``libEGL`` is found,
else OSMesa. When the chosen backend cannot work, rendering is disabled for this process
(``MUJOCO_GL=disable``) so physics still runs, and :data:`PROBLEM` says why; creating a camera
then raises :class:`pih.errors.RenderingUnavailable` with that message. With EGL or OSMesa it
also sets Mesa llvmpipe's raster threads (:data:`RASTER_THREADS`) unless the user did.
"""

from __future__ import annotations

import ctypes.util
import os

PACKAGES = {
    "egl": "libegl1 and libgl1-mesa-dri (Debian/Ubuntu: apt-get install libegl1 libgl1-mesa-dri)",
    "osmesa": "libosmesa6 (Debian/Ubuntu: apt-get install libosmesa6)",
}
_LIBRARIES = {"egl": "EGL", "osmesa": "OSMesa"}
_ONSCREEN = ("glfw", "glx", "enable", "enabled", "on", "true", "1")
_DISABLED = ("disable", "disabled", "off", "false", "0")

RASTER_THREADS = "0"
"""Mesa llvmpipe's raster threads (``LP_NUM_THREADS``) unless the user set it: 0 rasterises in
the rendering thread itself. A 60x60 wrist frame is one of llvmpipe's 64x64 tiles, so a raster
thread only adds a hand-off: 1.0 to 1.2 ms a frame against 1.4 to 1.7 ms with llvmpipe's default
(a thread per core) on the 2-core VM, 1.9 against 2.3 ms for a 240x240 video frame; the pixels
are the same (``tests/test_render.py``). It is set in ``os.environ``, so child processes inherit
it; a large frame would want the threads back (1280x720: 11.4 against 10.3 ms with 2 threads
here), so set ``LP_NUM_THREADS`` yourself for that. Mesa reads it when the first GL context is
created: a context made before ``import pih`` keeps llvmpipe's default (as ``MUJOCO_GL`` must also
be chosen before MuJoCo is imported)."""

PROBLEM: str | None = None
"""Why rendering cannot work in this process, or None."""

BACKEND: str = ""
"""The backend chosen (``egl``, ``osmesa``, an on-screen one the user asked for, or ``disable``)."""


def _problem_with(backend: str) -> str | None:
    if backend in _LIBRARIES:
        if ctypes.util.find_library(_LIBRARIES[backend]) is None:
            return f"MUJOCO_GL={backend} but lib{_LIBRARIES[backend]} is not installed; install {PACKAGES[backend]}"
        platform = os.environ.get("PYOPENGL_PLATFORM", "").lower().strip()
        if platform and platform != backend:
            return (f"PYOPENGL_PLATFORM={platform} does not match MUJOCO_GL={backend}; unset PYOPENGL_PLATFORM "
                    f"or set both to the same backend")
        return None
    if backend in _ONSCREEN or backend in _DISABLED:
        return None
    return f"MUJOCO_GL={backend} is not a rendering backend; use egl (needs {PACKAGES['egl']}) or osmesa"


def choose_backend() -> str:
    """Set ``MUJOCO_GL`` (and PyOpenGL's platform) if needed; return the backend in use."""
    global PROBLEM, BACKEND
    requested = os.environ.get("MUJOCO_GL", "").lower().strip()
    backend = requested
    if not backend:
        platform = os.environ.get("PYOPENGL_PLATFORM", "").lower().strip()
        if platform in _LIBRARIES:  # the user chose PyOpenGL's platform: render with the same one
            backend = platform
        else:
            backend = next((b for b, lib in _LIBRARIES.items() if ctypes.util.find_library(lib)), "egl")
    PROBLEM = _problem_with(backend)
    if PROBLEM is not None:
        backend = "disable"
    elif backend in _DISABLED:
        PROBLEM = f"rendering is disabled (MUJOCO_GL={requested}); unset it or set MUJOCO_GL=egl"
    os.environ["MUJOCO_GL"] = backend
    if backend in _LIBRARIES:
        os.environ.setdefault("PYOPENGL_PLATFORM", backend)
        os.environ.setdefault("LP_NUM_THREADS", RASTER_THREADS)
    BACKEND = backend
    return backend
