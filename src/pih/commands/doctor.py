"""``pih doctor``: what a user needs to know when something is off.

Prints the rendering backend and the result of a test render, package versions, threads, CUDA,
and cache locations and sizes. Exits 1 with the fix when rendering does not work.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("doctor", help="check rendering, versions, threads, CUDA and caches")
    p.set_defaults(func=run)


def _size(path: Path) -> int:
    return sum(f.stat().st_size for f in path.rglob("*") if f.is_file()) if path.exists() else 0


def _render_check() -> tuple[bool, str]:
    import mujoco

    from pih.errors import PihError
    from pih.sim.render import wrist_camera
    from pih.sim.scene import SceneConfig, build_model

    model = build_model(SceneConfig())
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    try:
        cam = wrist_camera(model, 60)
    except PihError as exc:
        return False, str(exc)
    try:
        start = time.perf_counter()
        for _ in range(20):
            image = cam.render(data)
        ms = (time.perf_counter() - start) / 20 * 1e3
    finally:
        cam.close()
    if image.std() == 0:
        return False, "test render is a blank image; the OpenGL backend is not drawing"
    return True, f"60x60 test render ok, {ms:.2f} ms/frame"


def run(args: argparse.Namespace) -> int:
    import gymnasium
    import mujoco
    import numpy as np

    import pih
    from pih.paths import cache_dir

    ok, render_msg = _render_check()
    print(f"rendering   MUJOCO_GL={os.environ.get('MUJOCO_GL')} PYOPENGL_PLATFORM={os.environ.get('PYOPENGL_PLATFORM')}: {render_msg}")
    print(f"versions    pih {pih.__version__}, mujoco {mujoco.__version__}, gymnasium {gymnasium.__version__}, numpy {np.__version__}")
    try:
        import torch

        cuda = f"CUDA available ({torch.cuda.get_device_name(0)})" if torch.cuda.is_available() else "no CUDA device (CPU only)"
        print(f"torch       {torch.__version__}, {torch.get_num_threads()} threads, {cuda}")
    except ImportError:
        print("torch       not installed")
    from pih.cpu import describe, native_bf16
    from pih.quantize import int8_weights

    print(f"cpu         {os.cpu_count()} cores, {describe()}; bf16 in hardware: "
          f"{'yes (pre-training under bf16 autocast)' if native_bf16() else 'no (pre-training in fp32)'}; "
          f"int8 exports: {int8_weights()} weights")
    root = cache_dir()
    print(f"cache       {root} ({_size(root) / 1e6:.1f} MB)")
    for sub in sorted(p for p in root.iterdir() if p.is_dir()):
        print(f"  {sub.name:<10} {_size(sub) / 1e6:.1f} MB")
    if not ok:
        print("doctor: rendering does not work; install Mesa EGL (apt-get install libegl1 libgl1-mesa-dri) "
              "or OSMesa (apt-get install libosmesa6) and set MUJOCO_GL=egl or osmesa", file=sys.stderr)
        return 1
    return 0
