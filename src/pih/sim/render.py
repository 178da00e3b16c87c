"""Offscreen rendering of the wrist camera (and outside views for videos and the report).

Rendering is configured for 60x60 frames on a CPU: no shadows (``shadowsize=0``), no
multisampling (``offsamples=0``), no reflections, an offscreen buffer no larger than needed
(see :mod:`pih.sim.scene`). OpenGL contexts do not survive ``fork``: create a camera inside the
process that uses it, and close it when done.
"""

from __future__ import annotations

import functools
import importlib.util
import os

import mujoco
import numpy as np

from pih.errors import RenderingUnavailable
from pih.sim import gl
from pih.sim.scene import NAMES


@functools.cache
def _load_triton_first() -> None:
    """Import triton (if installed) before the first GL context of this process.

    torch's CUDA wheels ship triton with its own LLVM; importing it *after* Mesa's llvmpipe has
    created a context segfaults the process (seen with torch 2.14.1 and Mesa's EGL), and
    torchvision, ``torch.compile`` and ``torch.use_deterministic_algorithms`` all import it. In
    the other order both work, so the renderer, the one place that creates contexts, loads it
    first (about 0.2 s, once).
    """
    if importlib.util.find_spec("triton") is not None:
        import triton  # noqa: F401


def make_renderer(model: mujoco.MjModel, height: int, width: int) -> mujoco.Renderer:
    """A :class:`mujoco.Renderer`, or :class:`RenderingUnavailable` naming what to install."""
    _load_triton_first()
    if gl.PROBLEM is not None:
        raise RenderingUnavailable(f"no working OpenGL backend: {gl.PROBLEM}")
    chosen = getattr(getattr(mujoco, "rendering", None), "classic", None)
    chosen = getattr(getattr(chosen, "gl_context", None), "_MUJOCO_GL", gl.BACKEND)
    if chosen != gl.BACKEND:
        raise RenderingUnavailable(
            f"mujoco was imported before pih and picked MUJOCO_GL={chosen or 'glfw'}; "
            f"import pih first, or set MUJOCO_GL={gl.BACKEND} in the environment"
        )
    backend = os.environ.get("MUJOCO_GL", "egl").lower()
    try:
        return mujoco.Renderer(model, height=height, width=width)
    except Exception as exc:  # context creation raises several unrelated types
        need = gl.PACKAGES.get(backend, "a working OpenGL backend")
        raise RenderingUnavailable(
            f"cannot create a headless OpenGL context with MUJOCO_GL={backend} ({type(exc).__name__}: "
            f"{str(exc).splitlines()[0] if str(exc) else 'no detail'}); install {need}, "
            f"or set MUJOCO_GL=osmesa with libosmesa6 installed"
        ) from exc


class Camera:
    """Renders one named camera to an RGB uint8 array (H, W, 3)."""

    def __init__(self, model: mujoco.MjModel, name: str, height: int, width: int) -> None:
        self._renderer = make_renderer(model, height, width)
        self._camera = model.camera(name).id
        self._out = np.empty((height, width, 3), dtype=np.uint8)

    def render(self, data: mujoco.MjData) -> np.ndarray:
        """Render the current state; returns a new (H, W, 3) uint8 array."""
        self._renderer.update_scene(data, camera=self._camera)
        self._renderer.render(out=self._out)
        return self._out.copy()

    def close(self) -> None:
        """Release the renderer."""
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None

    def __del__(self) -> None:  # best effort; callers should close explicitly
        try:
            self.close()
        except Exception:
            pass


def wrist_camera(model: mujoco.MjModel, size: int) -> Camera:
    """The first-person wrist camera, ``size`` x ``size`` pixels."""
    return Camera(model, NAMES.camera, size, size)


def outside_camera(model: mujoco.MjModel, size: int) -> Camera:
    """A third-person view of the platform for videos, ``size`` x ``size`` pixels."""
    return Camera(model, NAMES.outside_camera, size, size)


class LookAtCamera(Camera):
    """A free camera (not one of the model's) at ``distance`` m from a point it looks at, from
    ``azimuth`` and ``elevation`` degrees (MuJoCo's free-camera angles: elevation < 0 looks down);
    the point is set per frame with :meth:`look_at` (base frame, m). The report's close outside
    view follows the hole wherever an episode put it; the model's own cameras are unchanged.
    The model's offscreen buffer (``SceneConfig.render_buffer``) must be at least ``width`` and
    ``height``."""

    def __init__(self, model: mujoco.MjModel, height: int, width: int, distance: float, azimuth: float,
                 elevation: float) -> None:
        self._renderer = make_renderer(model, height, width)
        self._camera = mujoco.MjvCamera()
        self._camera.type = mujoco.mjtCamera.mjCAMERA_FREE
        self._camera.distance, self._camera.azimuth, self._camera.elevation = distance, azimuth, elevation
        self._out = np.empty((height, width, 3), dtype=np.uint8)

    def look_at(self, point: np.ndarray) -> None:
        """Aim at ``point`` (3,), base frame, m."""
        self._camera.lookat[:] = np.asarray(point, dtype=float)
