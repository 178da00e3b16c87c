"""The wrist camera and headless rendering: what the image shows, cheap settings, clear errors."""

from __future__ import annotations

import pih  # noqa: F401  (first: picks the headless GL backend before MuJoCo loads; registers the env)
import math
import os
import subprocess
import sys
import textwrap

import mujoco
import numpy as np
import pytest

from pih.envs.peg_in_hole import EnvConfig, PegInHoleEnv
from pih.errors import PihError, RenderingUnavailable
from pih.sim import render
from pih.sim.scene import NAMES, SceneConfig, build_model

START_POINTS = [(0.0, 0.0), (-0.02, -0.02), (0.02, -0.02), (-0.02, 0.02), (0.02, 0.02), (0.02, 0.0), (0.0, -0.02)]
"""Peg offsets from the hole centre: the corners and centre of the 40 mm start square (and two edges)."""


@pytest.fixture(scope="module")
def env() -> PegInHoleEnv:
    e = PegInHoleEnv(EnvConfig())
    yield e
    e.close()


def _project(model: mujoco.MjModel, data: mujoco.MjData, point: np.ndarray, size: int) -> tuple[float, float, float]:
    """Pixel (column, row) of a base-frame ``point`` in the wrist image, and its depth in front of the
    camera (m), from the camera's pose and vertical field of view (pinhole, square pixels)."""
    cam = model.camera(NAMES.camera).id
    rel = data.cam_xmat[cam].reshape(3, 3).T @ (point - data.cam_xpos[cam])  # camera frame: looks along -z
    focal = size / 2 / math.tan(math.radians(model.cam_fovy[cam]) / 2)
    return size / 2 + focal * rel[0] / -rel[2], size / 2 - focal * rel[1] / -rel[2], -rel[2]


def _luma(rgb: np.ndarray) -> float:
    return float(np.asarray(rgb, dtype=float) @ [0.299, 0.587, 0.114])


def test_wrist_image_is_60x60_rgb_uint8(env: PegInHoleEnv) -> None:
    obs, _ = env.reset(seed=0)
    assert obs["image"].shape == (60, 60, 3) and obs["image"].dtype == np.uint8
    assert obs["image"].std() > 10  # a picture, not a blank frame


@pytest.mark.parametrize("offset", START_POINTS, ids=lambda o: f"{o[0] * 1e3:+.0f},{o[1] * 1e3:+.0f}mm")
def test_from_the_start_square_the_camera_sees_the_peg_tip_and_the_hole(env: PegInHoleEnv, offset: tuple) -> None:
    obs, info = env.reset(seed=0, options={"hole": "random", "peg_offset": offset})
    image, size = obs["image"], env.config.scene.image_size
    hole, tip = info["hole_position"], env.tip()
    u, v, depth = _project(env.model, env.data, hole, size)
    edge_u, _, _ = _project(env.model, env.data, hole + [0.0, env.config.scene.hole_radius, 0.0], size)
    radius_px = abs(edge_u - u)
    assert depth > 0 and radius_px > 1.5  # in front of the camera and at least a few pixels wide
    assert radius_px <= u <= size - 1 - radius_px and radius_px <= v <= size - 1 - radius_px  # the whole hole
    tu, tv, tdepth = _project(env.model, env.data, tip, size)
    assert tdepth > 0 and 0 <= tu <= size - 1 and 0 <= tv <= size - 1
    # and the image shows them: the hole is a dark spot in the blue platform, the tip is the grey peg
    platform = np.median(image[image[..., 2] > image[..., 0] + 80], axis=0)  # the blue top surface
    hole_px = image[int(round(v)), int(round(u))]
    assert _luma(hole_px) < 0.4 * _luma(platform), (hole_px, platform)
    tip_px = image[int(round(tv)), int(round(tu))].astype(int)
    assert abs(tip_px[2] - tip_px[0]) < 40 and _luma(tip_px) > 100, tip_px


def test_camera_is_rigid_on_the_end_effector(env: PegInHoleEnv) -> None:
    cam = env.model.camera(NAMES.camera).id
    poses = []
    for offset in START_POINTS[:3]:
        env.reset(seed=0, options={"peg_offset": offset})
        poses.append((env.data.cam_xpos[cam] - env.tip(), env.data.cam_xmat[cam].copy()))
    for rel, rot in poses:
        np.testing.assert_allclose(rel, env.config.scene.camera_pos, atol=1e-9)
        np.testing.assert_allclose(rot, poses[0][1], atol=1e-12)


def test_the_image_follows_the_hole(env: PegInHoleEnv) -> None:
    """Moving the peg relative to the hole moves the dark spot in the image the way projection says."""
    spots = []
    for offset in ((-0.01, 0.0), (0.01, 0.0)):
        obs, _ = env.reset(seed=0, options={"peg_offset": offset})
        dark = np.argwhere(obs["image"].astype(float) @ [0.299, 0.587, 0.114] < 40)
        dark = dark[dark[:, 0] > 10]  # the hole, not the background above the table
        spots.append(dark.mean(axis=0))
    assert spots[0][0] < spots[1][0] - 3  # peg behind the hole (-x): the hole is further up the image


def test_render_settings_are_cheap() -> None:
    model = build_model(SceneConfig())
    assert model.vis.quality.shadowsize == 0
    assert model.vis.quality.offsamples == 0
    assert model.vis.global_.offwidth == 60 and model.vis.global_.offheight == 60
    assert not model.light_castshadow.any()
    assert not model.mat_reflectance.any()


def test_outside_view_enlarges_the_buffer_only_when_asked() -> None:
    video = PegInHoleEnv(EnvConfig(observe_image=False, video_size=120), render_mode="rgb_array")
    try:
        assert video.model.vis.global_.offwidth == 120
        video.reset(seed=0)
        assert video.render().shape == (120, 120, 3)
    finally:
        video.close()


def test_cameras_close_and_a_closed_env_can_render_again(env: PegInHoleEnv) -> None:
    camera = render.wrist_camera(env.model, 60)
    camera.close()
    camera.close()  # idempotent
    local = PegInHoleEnv(EnvConfig())
    first, _ = local.reset(seed=0)
    local.close()
    again, _ = local.reset(seed=0)  # a new context after close
    np.testing.assert_array_equal(first["image"], again["image"])
    local.close()


def test_renderer_failure_becomes_rendering_unavailable_naming_the_package(monkeypatch: pytest.MonkeyPatch) -> None:
    def broken(*args: object, **kwargs: object) -> None:
        raise RuntimeError("eglInitialize failed\nmore detail")

    monkeypatch.setattr(mujoco, "Renderer", broken)
    with pytest.raises(RenderingUnavailable, match="eglInitialize failed") as caught:
        PegInHoleEnv(EnvConfig()).reset(seed=0)
    message = str(caught.value)
    assert isinstance(caught.value, PihError) and "\n" not in message
    assert "eglInitialize failed" in message
    assert "libegl1" in message or "libosmesa6" in message


def _run(code: str, **env: str) -> subprocess.CompletedProcess:
    environ = {k: v for k, v in os.environ.items() if k not in ("MUJOCO_GL", "PYOPENGL_PLATFORM")}
    environ.update(env)
    return subprocess.run([sys.executable, "-c", textwrap.dedent(code)], env=environ, capture_output=True,
                          text=True, timeout=120)


PROBE = """
    import pih
    from pih.envs.peg_in_hole import EnvConfig, PegInHoleEnv
    from pih.errors import RenderingUnavailable
    import numpy as np
    blind = PegInHoleEnv(EnvConfig(observe_image=False))   # physics works without rendering
    blind.reset(seed=0)
    blind.step(np.zeros(3))
    try:
        PegInHoleEnv(EnvConfig()).reset(seed=0)
        print("RENDERED")
    except RenderingUnavailable as exc:
        print("UNAVAILABLE", exc)
"""


@pytest.mark.parametrize(
    ("setup", "env", "package"),
    [
        ("", {"MUJOCO_GL": "nosuchbackend"}, "libegl1"),
        # a minimal machine: neither libEGL nor libOSMesa can be found
        ("import ctypes.util; ctypes.util.find_library = lambda name: None\n", {}, "libegl1"),
        ("import ctypes.util; ctypes.util.find_library = lambda name: None\n", {"MUJOCO_GL": "osmesa"}, "libosmesa6"),
        ("", {"MUJOCO_GL": "egl", "PYOPENGL_PLATFORM": "osmesa"}, "PYOPENGL_PLATFORM"),
    ],
    ids=["bogus-backend", "no-gl-libraries", "osmesa-missing", "platform-mismatch"],
)
def test_no_working_backend_gives_a_one_line_error_naming_the_package(setup: str, env: dict, package: str) -> None:
    result = _run(setup + textwrap.dedent(PROBE), **env)
    assert result.returncode == 0, result.stderr
    line = result.stdout.strip().splitlines()[-1]
    assert line.startswith("UNAVAILABLE"), line
    assert package in line and ("install" in line or "unset" in line)


def test_torchvision_and_deterministic_mode_work_after_rendering() -> None:
    """triton's LLVM used to segfault a process that already held a Mesa context; importing
    torchvision and switching torch's deterministic mode (pre-training does, in a process that
    may have rendered) both import it."""
    result = _run(
        """
        import pih, gymnasium as gym
        env = gym.make("pih/PegInHole-v0")
        obs, _ = env.reset(seed=0)
        assert obs["image"].std() > 0
        import torchvision  # imports triton
        import torch
        torch.use_deterministic_algorithms(True)  # imports torch._inductor
        torch.use_deterministic_algorithms(False)
        obs, _ = env.reset(seed=1)
        assert obs["image"].std() > 0
        print("ok")
        """
    )
    assert result.returncode == 0, result.stderr[-500:]
    assert result.stdout.strip().endswith("ok")


_FRAMES = """
    import os, sys, numpy as np
    import pih, gymnasium as gym
    env = gym.make("pih/PegInHole-v0", render_mode="rgb_array")
    frames = []
    for seed in range(3):
        obs, _ = env.reset(seed=seed)
        for _ in range(4):
            frames.append(obs["image"])
            obs, *_ = env.step(np.array([0.001, -0.001, -0.002]))
        frames.append(env.render()[::7, ::7])
    task_dir = "/proc/self/task"  # Linux: one entry per thread, its name in comm
    tasks = [open(f"{task_dir}/{t}/comm").read().strip() for t in (os.listdir(task_dir) if os.path.isdir(task_dir) else [])]
    print(os.environ.get("LP_NUM_THREADS"), sum(name.startswith("llvmpipe") for name in tasks), flush=True)
    np.save(sys.argv[1], np.concatenate([f.ravel() for f in frames]))
"""


def test_llvmpipe_renders_in_the_calling_thread_unless_told_and_the_pixels_do_not_change(tmp_path) -> None:
    """pih sets ``LP_NUM_THREADS=0`` (faster for 60x60 frames) only where the user set nothing,
    Mesa then starts no raster thread (and the user's count where one was set), and the wrist and
    outside frames are the same whatever the raster thread count."""
    outs, raster = {}, {}
    for setting in (None, "2", "1"):
        environ = {k: v for k, v in os.environ.items() if k not in ("MUJOCO_GL", "PYOPENGL_PLATFORM", "LP_NUM_THREADS")}
        if setting is not None:
            environ["LP_NUM_THREADS"] = setting
        out = tmp_path / f"{setting}.npy"
        result = subprocess.run([sys.executable, "-c", textwrap.dedent(_FRAMES), str(out)], env=environ,
                                capture_output=True, text=True, timeout=120)
        assert result.returncode == 0, result.stderr[-500:]
        value, threads = result.stdout.split()
        assert value == (setting or "0")
        outs[setting], raster[setting] = np.load(out), int(threads)
    if raster["2"] > 0:  # Mesa's llvmpipe (a GPU driver starts no llvmpipe threads)
        assert raster == {None: 0, "2": 2, "1": 1}
    assert outs[None].std() > 0
    assert np.array_equal(outs[None], outs["2"]) and np.array_equal(outs[None], outs["1"])
