"""Domain randomisation of the wrist image: scene look, light, distractors, camera (never physics).

With ``EnvConfig.domain_randomization`` on (the ``visual`` condition set) the environment builds
its model with :func:`build_randomizable_model` (the scene of :func:`pih.sim.scene.build_mjcf`
plus a checker texture on the table and two distractor geoms) and, at every reset, draws a new
look with :meth:`SceneRandomizer.draw` from the episode's own stream:

- table: colour (each channel uniform in ``table_rgb``) and checker size (``texrepeat``);
  platform: its blue shifted by up to ``platform_rgb_jitter`` per channel;
- light: the key light's direction tilted by up to ``light_tilt_deg``, its and the headlight's
  intensity scaled by ``light_gain``;
- distractors: one or two boxes/cylinders on the table, outside the platform (at least
  ``distractor_clearance`` m beyond its edge), below its top; visual only (``contype`` and
  ``conaffinity`` 0, no mass), so nothing can touch them; an unused one is parked under the table;
- camera mount error: the wrist camera moved by up to ``mount_shift`` m per axis and turned by up
  to ``mount_turn_deg`` about a random axis, fixed for the episode;
- image (per frame, :meth:`SceneRandomizer.camera`): exposure gain (log-uniform in ``exposure``),
  white-balance gains per channel (uniform ``1 +- white_balance``), both per episode, then
  Gaussian pixel noise of a per-episode std uniform in ``pixel_noise`` (uint8 levels) per pixel
  and frame.

Everything drawn is a rendering parameter (materials, lights, camera pose, geoms that do not
collide), so the same seed and actions give the same physics with and without it (tested).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import mujoco
import numpy as np

from pih.sim.scene import NAMES, SceneConfig, build_mjcf
from pih.sim.windows import add_window_history

TABLE_MATERIAL = "table"
PLATFORM_MATERIAL = "platform"
KEY_LIGHT = "key"
TABLE_TEXTURE = "table_checker"
DISTRACTORS = ("distractor_box", "distractor_cylinder")
"""Names of the distractor geoms :func:`build_randomizable_model` adds to the world body."""
PARKED_Z = -0.5
"""Height of an unused distractor, m (under the table, out of every view)."""


@dataclass(frozen=True)
class RandomizationRanges:
    """How far each drawn quantity may go (see the module docstring); SI units, degrees, uint8 levels."""

    table_rgb: tuple[float, float] = (0.2, 0.85)
    texrepeat: tuple[float, float] = (4.0, 40.0)
    platform_rgb_jitter: float = 0.08
    light_tilt_deg: float = 25.0
    light_gain: tuple[float, float] = (0.6, 1.3)
    distractor_half_size: tuple[float, float] = (0.005, 0.012)
    distractor_half_height: tuple[float, float] = (0.003, 0.012)
    distractor_clearance: float = 0.004
    distractor_reach: float = 0.04
    """Farthest a distractor's centre lies beyond the platform's edge, m."""
    mount_shift: float = 0.002
    mount_turn_deg: float = 1.5
    exposure: tuple[float, float] = (0.8, 1.25)
    white_balance: float = 0.08
    pixel_noise: tuple[float, float] = (1.0, 4.0)


RANGES = RandomizationRanges()
"""The ranges the environment uses (one flag turns them on; they are not settings of their own)."""


def build_randomizable_model(scene: SceneConfig, *, tiltable: bool = False, history: int = 0) -> mujoco.MjModel:
    """The scene of ``scene`` (``tiltable``: see :func:`pih.sim.scene.build_mjcf`; ``history``:
    see :func:`pih.sim.scene.build_model`) plus what
    randomisation changes: a checker texture on the table material and the :data:`DISTRACTORS`
    (parked under the table until drawn). Its physics equals :func:`pih.sim.scene.build_model`'s:
    the added geoms are massless and never collide."""
    spec = mujoco.MjSpec.from_string(build_mjcf(scene, tiltable=tiltable))
    spec.add_texture(name=TABLE_TEXTURE, type=mujoco.mjtTexture.mjTEXTURE_2D,
                     builtin=mujoco.mjtBuiltin.mjBUILTIN_CHECKER, width=64, height=64,
                     rgb1=[1.0, 1.0, 1.0], rgb2=[0.72, 0.72, 0.72])
    table = next(m for m in spec.materials if m.name == TABLE_MATERIAL)
    textures = list(table.textures)
    textures[int(mujoco.mjtTextureRole.mjTEXROLE_RGB)] = TABLE_TEXTURE
    table.textures = textures
    for name, kind in zip(DISTRACTORS, (mujoco.mjtGeom.mjGEOM_BOX, mujoco.mjtGeom.mjGEOM_CYLINDER)):
        spec.worldbody.add_geom(name=name, type=kind, size=[0.01, 0.01, 0.01], pos=[0.0, 0.0, PARKED_Z],
                                rgba=[0.8, 0.2, 0.2, 1.0], contype=0, conaffinity=0, group=2, density=0)
    if history:
        add_window_history(spec, history)
    return spec.compile()


def _rotation_quat(axis: np.ndarray, angle: float) -> np.ndarray:
    q = np.zeros(4)
    mujoco.mju_axisAngle2Quat(q, axis / np.linalg.norm(axis), angle)
    return q


class SceneRandomizer:
    """Draws an episode's look into a model from :func:`build_randomizable_model` and applies the
    camera's image effects. One per environment; the nominal values are read at construction."""

    def __init__(self, model: mujoco.MjModel, ranges: RandomizationRanges = RANGES) -> None:
        self.ranges = ranges
        self._table = model.material(TABLE_MATERIAL).id
        self._platform = model.material(PLATFORM_MATERIAL).id
        self._light = model.light(KEY_LIGHT).id
        self._camera = model.camera(NAMES.camera).id
        self._geoms = [model.geom(n).id for n in DISTRACTORS]
        self._nominal = {
            "platform_rgba": model.mat_rgba[self._platform].copy(),
            "light_dir": model.light_dir[self._light].copy(),
            "light_diffuse": model.light_diffuse[self._light].copy(),
            "head_diffuse": np.array(model.vis.headlight.diffuse), "head_ambient": np.array(model.vis.headlight.ambient),
            "cam_pos": model.cam_pos[self._camera].copy(), "cam_quat": model.cam_quat[self._camera].copy(),
        }
        self._rng = np.random.default_rng(0)
        self.gains = np.ones(3)
        """This episode's image gains per channel (exposure times white balance)."""
        self.noise_std = 0.0
        """This episode's pixel noise std, uint8 levels."""

    def draw(self, model: mujoco.MjModel, hole_xy: np.ndarray, platform_half: float, rng: np.random.Generator) -> None:
        """Write a new look into ``model`` for an episode whose hole is at ``hole_xy`` (2,) m on a
        platform of half side ``platform_half`` m; ``rng`` is the episode's stream (kept for the
        per-frame pixel noise). Call before ``mj_forward`` (the camera pose enters kinematics)."""
        self._rng = rng
        self._surfaces(model, rng)
        self._lights(model, rng)
        self._distractors(model, np.asarray(hole_xy, dtype=float), platform_half, rng)
        self._mount(model, rng)
        r = self.ranges
        exposure = math.exp(rng.uniform(math.log(r.exposure[0]), math.log(r.exposure[1])))
        self.gains = exposure * rng.uniform(1 - r.white_balance, 1 + r.white_balance, 3)
        self.noise_std = float(rng.uniform(*r.pixel_noise))

    def camera(self, image: np.ndarray) -> np.ndarray:
        """The image (H, W, 3) uint8 as the camera delivers it: gains, pixel noise, rounding."""
        out = image.astype(np.float32) * self.gains.astype(np.float32)
        out += self._rng.standard_normal(image.shape, dtype=np.float32) * np.float32(self.noise_std)
        return np.clip(np.rint(out), 0, 255).astype(np.uint8)

    def _surfaces(self, model: mujoco.MjModel, rng: np.random.Generator) -> None:
        r = self.ranges
        model.mat_rgba[self._table, :3] = rng.uniform(*r.table_rgb, 3)
        model.mat_texrepeat[self._table] = rng.uniform(*r.texrepeat)
        jitter = rng.uniform(-r.platform_rgb_jitter, r.platform_rgb_jitter, 3)
        model.mat_rgba[self._platform, :3] = np.clip(self._nominal["platform_rgba"][:3] + jitter, 0.0, 1.0)

    def _lights(self, model: mujoco.MjModel, rng: np.random.Generator) -> None:
        r, n = self.ranges, self._nominal
        axis = np.cross(n["light_dir"], rng.normal(size=3))
        turn = _rotation_quat(axis, math.radians(rng.uniform(0.0, r.light_tilt_deg)))
        direction = np.zeros(3)
        mujoco.mju_rotVecQuat(direction, n["light_dir"], turn)
        model.light_dir[self._light] = direction
        gain = rng.uniform(*r.light_gain)
        model.light_diffuse[self._light] = np.clip(n["light_diffuse"] * gain, 0.0, 1.0)
        model.vis.headlight.diffuse = np.clip(n["head_diffuse"] * gain, 0.0, 1.0)
        model.vis.headlight.ambient = np.clip(n["head_ambient"] * rng.uniform(*r.light_gain), 0.0, 1.0)

    def _distractors(self, model: mujoco.MjModel, hole_xy: np.ndarray, platform_half: float,
                     rng: np.random.Generator) -> None:
        r = self.ranges
        shown = int(rng.integers(1, len(self._geoms) + 1))
        for i, geom in enumerate(self._geoms):
            half, height = rng.uniform(*r.distractor_half_size), rng.uniform(*r.distractor_half_height)
            theta = rng.uniform(0.0, 2 * math.pi)
            out = platform_half + math.sqrt(2) * half + r.distractor_clearance  # edge-to-edge gap at any angle
            reach = rng.uniform(out, platform_half + r.distractor_reach)
            ray = np.array([math.cos(theta), math.sin(theta)])
            xy = hole_xy + reach * ray / np.abs(ray).max()  # a point on a square ring round the platform
            model.geom_size[geom] = [half, half, height] if i == 0 else [half, height, 0.0]  # box / cylinder
            model.geom_pos[geom] = [*xy, height if i < shown else PARKED_Z]
            model.geom_rgba[geom, :3] = rng.uniform(0.05, 0.95, 3)

    def _mount(self, model: mujoco.MjModel, rng: np.random.Generator) -> None:
        r, n = self.ranges, self._nominal
        model.cam_pos[self._camera] = n["cam_pos"] + rng.uniform(-r.mount_shift, r.mount_shift, 3)
        turn = _rotation_quat(rng.normal(size=3), math.radians(rng.uniform(0.0, r.mount_turn_deg)))
        quat = np.zeros(4)
        mujoco.mju_mulQuat(quat, n["cam_quat"], turn)
        model.cam_quat[self._camera] = quat
