"""``pih/PegInHole-v0``: the paper's insertion task as a gymnasium environment.

Control: every ``control_period`` seconds (default 0.05 s, 20 Hz) the policy sends an action
``a`` (3,) float32, metres, base frame: the desired change of the end-effector position. It is
clipped to ``[-max_step, max_step]`` per axis (default 2 mm) and added to the servo's set-point;
then ``control_period / timestep`` physics substeps run (50 at 1 ms). An action that is not three
finite numbers raises ``ValueError`` and nothing is integrated.

Protective stop: the contact force (the sensor's force less the peg's weight) is averaged over
each window of ``monitor_substeps`` substeps (10 ms by default, the stop's filter); when a
window's mean exceeds ``outcomes.force_limit`` the physics stops there and the episode ends with
``force_abort``. Each window runs as one ``mj_step(nstep=...)`` call; the model's sensor history
gives back every substep's wrench and contact flag (:mod:`pih.sim.windows`), the same numbers a
per-substep loop reads. A period in which MuJoCo warns raises :class:`SimulationError` (its
readings are not used: MuJoCo's automatic reset also clears the history).

Observation (dict):
- ``image`` (60, 60, 3) uint8: RGB from the wrist camera, rendered once per control step.
- ``ft`` (6,) float32: wrist wrench (fx, fy, fz in N; tx, ty, tz in N*m), sensor frame, axes
  parallel to the base frame, the flange's wrench on the peg (reads +m g in fz at rest); see
  :mod:`pih.sim.sensors`. It is the mean wrench over the control period just run (the sensor's
  anti-aliasing filter: a stiff contact chatters at ~150 Hz while sliding, which a 20 Hz sample
  would alias), plus the configured bias and noise, saturated at the sensor range. After
  ``reset`` it is the wrench at rest. With ``ft_realism`` set, the period mean is replaced by a
  real sensor's signal chain (low-pass, per-episode bias, drift, white noise;
  :mod:`pih.sim.ft_realism`) before the bias, noise and saturation above.
- ``ee`` (3,) float32: the peg tip (centre of the peg's bottom face) in the base frame, metres,
  as measured by the joint encoders.

Reset: the hole is at the training location (``options={"hole": "fixed"}``, the default), drawn
uniformly over a ``2 * hole_workspace_half`` square around it (``"random"``, default 200 mm), or
given explicitly as ``(x, y)``. The peg tip starts uniformly in the 40 mm square around the hole
centre, 20 mm above the rim (``options={"peg_offset": (dx, dy)}`` fixes it). The start relative to
the hole and the hole position come from separate random streams of the reset seed, so one seed
gives the same relative start under every hole option (the study's paired comparisons across
protocols rely on it). The same seed gives the same episode, bit for bit. The sensor realism and the domain randomisation
(``domain_randomization``, :mod:`pih.sim.randomize`: scene look, light, distractors, camera mount
and image effects, drawn per episode) draw from two further streams of the same reset seed, so
turning either on changes neither the start nor the hole, nor (randomisation) the physics. A peg
tilt drawn per episode (``tilt_max_deg``, read back as :attr:`PegInHoleEnv.peg_tilt`) comes from a
fourth such stream, so it too leaves the start and the hole of every seed as they were.

``info``: ``outcome`` so far, ``paper_outcome`` (the paper's grade of it, see
:func:`pih.envs.outcomes.paper_grade`), ``protective_stop`` (whether the stop tripped), ``depth`` (m below the rim while the tip is within the hole's
radius of its axis, else 0), ``peak_force`` (N, the largest window mean so far),
``hole_position`` (x, y, z of the hole centre at the rim, base frame, m) and ``phase`` (contact
phase from the state: ``approach`` before the first touch, ``align`` after it, ``insert`` once
inside the hole; the expert reports its own phase with each action).

Reward: 1 on the step that completes a full insertion, else 0 (the study uses outcomes).

After ``terminated``: a further step keeps ``terminated``, the outcome and a reward of 0, but the
physics runs on (after a ``force_abort`` nothing holds the robot back); call ``reset``. A vector
env's automatic reset (Gymnasium's autoreset) calls ``reset()`` without options, so from its
second episode on the hole is ``fixed`` whatever the first reset asked for: for random holes in
a vector env, reset it yourself with the options. ``copy.deepcopy`` and ``pickle`` give an env
that continues the episode bit for bit (its renderers are made again on the first frame).
"""

from __future__ import annotations

import dataclasses
import math
import numbers
from dataclasses import dataclass, field
from typing import Any

import gymnasium as gym
import mujoco
import numpy as np
from gymnasium import spaces

from pih.envs.outcomes import EpisodeProgress, Outcome, OutcomeThresholds, classify, is_terminal, paper_grade
from pih.errors import PihError
from pih.sim.ft_realism import FTRealism, FTSignalChain
from pih.sim.randomize import SceneRandomizer, build_randomizable_model
from pih.sim.render import Camera, outside_camera, wrist_camera
from pih.sim.robot import GRAVITY, make_robot
from pih.sim.scene import MAX_TILT_DEG, NAMES, SceneConfig, build_model, tilt_quat
from pih.sim.sensors import RANGE as FT_RANGE
from pih.sim.sensors import FTNoise, ForceTorqueSensor
from pih.sim.windows import PeriodHistory

PHASES: tuple[str, ...] = ("approach", "align", "insert")

LATER_FIELDS: dict[str, Any] = {"ft_realism": None, "domain_randomization": False, "conditions": "ideal",
                                "tilt_max_deg": 0.0}
"""Fields added after the first env config format, with their defaults: :meth:`EnvConfig.to_dict`
writes them only when they differ, so a default config's JSON is what it always was (and a file
without them reads as today's ideal testbed)."""
_SENSOR_STREAM, _SCENE_STREAM, _TILT_STREAM = 1, 2, 3
"""Tags of the episode streams of the sensor chain, the domain randomisation and the peg tilt."""


class SimulationError(RuntimeError):
    """MuJoCo reported a warning (an instability or a full buffer) while stepping."""


def _finite(*values: object) -> bool:
    """Whether every value is a real number (not a bool) and finite."""
    return all(isinstance(v, numbers.Real) and not isinstance(v, (bool, np.bool_)) and math.isfinite(v) for v in values)


@dataclass(frozen=True)
class EnvConfig:
    """Task parameters; the scene's own parameters are in ``scene``."""

    scene: SceneConfig = field(default_factory=SceneConfig)
    ft_noise: FTNoise = field(default_factory=FTNoise)
    outcomes: OutcomeThresholds = field(default_factory=OutcomeThresholds)
    control_period: float = 0.05
    """Seconds between actions (the policy rate is 1 / control_period)."""
    monitor_substeps: int = 10
    """Physics substeps per window of the protective stop (its filter and check interval)."""
    max_step: float = 0.002
    """Largest set-point change per action and axis, m."""
    start_height: float = 0.020
    """Initial tip height above the rim, m (the paper's 20 mm)."""
    start_half_size: float = 0.020
    """Half side of the square of initial tip positions around the hole centre, m (40 mm)."""
    hole_workspace_half: float = 0.100
    """Half side of the square the hole is drawn from under ``hole="random"``, m (200 mm)."""
    observe_image: bool = True
    """Render the wrist image; without it the observation has no ``image`` key (faster)."""
    video_size: int = 240
    """Side of the outside view returned by ``render()`` in ``rgb_array`` mode, pixels."""
    ft_realism: FTRealism | None = None
    """A real sensor's signal chain on the F/T reading (:mod:`pih.sim.ft_realism`); None: the ideal mean."""
    domain_randomization: bool = False
    """Draw the scene's look, light, distractors and camera effects per episode (:mod:`pih.sim.randomize`)."""
    conditions: str = "ideal"
    """Name of the condition set that produced this config (:mod:`pih.envs.conditions`); a label only."""
    tilt_max_deg: float = 0.0
    """Largest peg tilt drawn per episode, degrees (0: none; at most :data:`pih.sim.scene.MAX_TILT_DEG`):
    the angle uniform in [0, tilt_max_deg], the azimuth uniform in [0, 360), about the tip (as
    ``scene.peg_tilt_deg``, which must then be 0). Uniform in angle, not over the spherical cap
    (whose density grows as sin(angle) and would put most episodes near the maximum): every
    misalignment up to the maximum is equally represented."""

    def __post_init__(self) -> None:
        for name, kind in (("scene", SceneConfig), ("ft_noise", FTNoise), ("outcomes", OutcomeThresholds)):
            if not isinstance(getattr(self, name), kind):
                raise PihError(f"invalid env setting: {name} must be a {kind.__name__}")
        for name in ("control_period", "max_step", "start_height", "start_half_size", "hole_workspace_half",
                     "tilt_max_deg"):
            if not _finite(getattr(self, name)):
                raise PihError(f"invalid env setting: {name} must be a finite number, got {getattr(self, name)!r}")
        sub = self.control_period / self.scene.timestep
        if self.control_period <= 0 or abs(sub - round(sub)) > 1e-6 or round(sub) < 1:
            raise PihError(
                f"invalid env setting: control_period must be a positive multiple of the timestep "
                f"({self.scene.timestep} s), got {self.control_period}"
            )
        checks = [
            (isinstance(self.monitor_substeps, numbers.Integral) and self.monitor_substeps >= 1, "monitor_substeps must be an integer >= 1"),
            (self.max_step > 0, "max_step must be positive"),
            (self.start_height > 0, "start_height must be positive"),
            (self.start_half_size >= 0 and self.hole_workspace_half >= 0, "start and workspace sizes must be >= 0"),
            (isinstance(self.video_size, numbers.Integral) and self.video_size >= 16, "video_size must be an integer >= 16"),
            (isinstance(self.observe_image, (bool, np.bool_)), "observe_image must be true or false"),
            (isinstance(self.domain_randomization, (bool, np.bool_)), "domain_randomization must be true or false"),
            (self.ft_realism is None or isinstance(self.ft_realism, FTRealism), "ft_realism must be an FTRealism or null"),
            (isinstance(self.conditions, str) and bool(self.conditions), "conditions must be a non-empty name"),
            (self.hole_workspace_half + self.start_half_size + 0.01 <= self.scene.workspace_half_size,
             "hole workspace plus start square exceeds the robot's reach (scene.workspace_half_size)"),
            (self.start_half_size + self.scene.peg_radius + 0.005 <= self.scene.platform_half_size,
             "the start square must lie on the platform"),
            (self.outcomes.full_depth < self.scene.hole_depth, "outcomes.full_depth must be below scene.hole_depth"),
            (self.scene.chamfer <= self.outcomes.entry_depth,
             "scene.chamfer must not exceed outcomes.entry_depth (a peg resting on the chamfer has not entered)"),
            (0 <= self.tilt_max_deg <= MAX_TILT_DEG, f"tilt_max_deg must be in [0, {MAX_TILT_DEG:g}] degrees"),
            (self.tilt_max_deg == 0 or self.scene.peg_tilt_deg == 0,
             "set either scene.peg_tilt_deg (a fixed tilt) or tilt_max_deg (drawn per episode), not both"),
        ]
        for ok, message in checks:
            if not ok:
                raise PihError(f"invalid env setting: {message}")

    @property
    def substeps(self) -> int:
        """Physics substeps per control period."""
        return int(round(self.control_period / self.scene.timestep))

    def to_dict(self) -> dict:
        """JSON-ready dict; the :data:`LATER_FIELDS` (and the scene's own later fields, see
        :meth:`SceneConfig.to_dict`) only where they differ from their defaults."""
        d = dataclasses.asdict(self)
        d["scene"] = self.scene.to_dict()
        for name, default in LATER_FIELDS.items():
            if d[name] == default:
                del d[name]
        return d

    @classmethod
    def from_dict(cls, d: dict) -> "EnvConfig":
        """Inverse of :meth:`to_dict` (tuples restored from JSON lists); unknown keys raise :class:`PihError`."""
        def build(kind: type, x: Any, where: str) -> Any:
            if not isinstance(x, dict):
                raise PihError(f"invalid env config: {where} must be a mapping, got {type(x).__name__}")
            known = {f.name for f in dataclasses.fields(kind)}
            unknown = sorted(set(x) - known)
            if unknown:
                raise PihError(f"invalid env config: unknown {where} keys {unknown}; known: {sorted(known)}")
            return kind(**{k: tuple(v) if isinstance(v, list) else v for k, v in x.items()})

        d = dict(d)
        parts = {
            "scene": build(SceneConfig, d.pop("scene", {}), "scene"),
            "ft_noise": build(FTNoise, d.pop("ft_noise", {}), "ft_noise"),
            "outcomes": build(OutcomeThresholds, d.pop("outcomes", {}), "outcomes"),
        }
        realism = d.pop("ft_realism", None)
        if realism is not None:
            parts["ft_realism"] = build(FTRealism, realism, "ft_realism")
        return build(cls, {**d, **parts}, "env")


class PegInHoleEnv(gym.Env):
    """The simulated testbed; see the module docstring for spaces, frames and units."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": 20}

    def __init__(self, config: EnvConfig | None = None, render_mode: str | None = None, **overrides: Any) -> None:
        cfg = config or EnvConfig()
        if overrides:
            unknown = sorted(set(overrides) - {f.name for f in dataclasses.fields(EnvConfig)})
            if unknown:
                raise PihError(f"unknown env settings {unknown}; see pih.envs.peg_in_hole.EnvConfig")
            cfg = dataclasses.replace(cfg, **overrides)
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise PihError(f"unknown render_mode {render_mode!r}; use one of {self.metadata['render_modes']}")
        if render_mode is not None:
            buffer = max(cfg.scene.image_size, cfg.video_size)
            cfg = dataclasses.replace(cfg, scene=cfg.scene.replace(render_buffer=buffer))
        self.config = cfg
        self.render_mode = render_mode
        self.metadata = {**self.metadata, "render_fps": int(round(1 / cfg.control_period))}
        tiltable = cfg.tilt_max_deg > 0
        build = build_randomizable_model if cfg.domain_randomization else build_model
        self._chunks = self._monitor_chunks(cfg.substeps, cfg.monitor_substeps)
        self.model = build(cfg.scene, tiltable=tiltable, history=cfg.substeps)
        self.data = mujoco.MjData(self.model)
        self._history = PeriodHistory(self.model, self.data)
        self.robot = make_robot(self.model, cfg.scene)
        self.ft_sensor = ForceTorqueSensor(self.model, cfg.ft_noise)
        self._ft_chain = None if cfg.ft_realism is None else FTSignalChain(cfg.ft_realism, cfg.scene.timestep)
        self._randomizer = SceneRandomizer(self.model) if cfg.domain_randomization else None
        self._sensed = np.zeros(6)
        """The sensor chain's output behind the last ``ft`` observation (with ``ft_realism`` only)."""
        self._platform = self.model.body(NAMES.platform_body).id
        self._peg = self.model.body(NAMES.peg_body).id
        self._tilt = (cfg.scene.peg_tilt_deg, cfg.scene.peg_tilt_azimuth_deg)
        self._peg_weight = np.array([0.0, 0.0, cfg.scene.peg_mass * GRAVITY])
        self._wrist: Camera | None = None
        self._outside: Camera | None = None
        self._wrenches = np.zeros((cfg.substeps, 6))
        """The true wrench of every substep of the current control period (the filters' input)."""
        self._wrench = np.zeros(6)
        """The filtered (period-mean) true wrench behind the last ``ft`` observation."""
        self.action_space = spaces.Box(-cfg.max_step, cfg.max_step, shape=(3,), dtype=np.float32)
        self.observation_space = self._make_observation_space()
        self._hole = np.zeros(3)
        self._hole_xyz = (0.0, 0.0, 0.0)
        self._progress = EpisodeProgress()
        self._ready = False

    # ----------------------------------------------------------------- spaces
    def _make_observation_space(self) -> spaces.Dict:
        s = self.config.scene
        reach = self.robot.reach()
        obs = {
            "ft": spaces.Box(-FT_RANGE.astype(np.float32), FT_RANGE.astype(np.float32), dtype=np.float32),
            "ee": spaces.Box((reach[:, 0] - 0.01).astype(np.float32), (reach[:, 1] + 0.01).astype(np.float32),
                             dtype=np.float32),
        }
        if self.config.observe_image:
            obs["image"] = spaces.Box(0, 255, shape=(s.image_size, s.image_size, 3), dtype=np.uint8)
        return spaces.Dict(obs)

    @staticmethod
    def _monitor_chunks(substeps: int, every: int) -> list[tuple[int, int]]:
        """(start, stop) substep indices of the protective stop's windows in one control period."""
        every = max(1, min(every, substeps))
        return [(i, min(i + every, substeps)) for i in range(0, substeps, every)]

    # ----------------------------------------------------------------- reset
    def reset(self, *, seed: int | None = None, options: dict | None = None) -> tuple[dict, dict]:
        """Start an episode: ``options`` ``hole`` ("fixed", "random" or (x, y) m, base frame) and
        ``peg_offset`` ((dx, dy) m from the hole centre); returns the observation and info.
        Bad options raise :class:`PihError`."""
        super().reset(seed=seed)
        options = dict(options or {})
        start_rng, hole_rng, sensor_rng, scene_rng, tilt_rng = self._episode_streams()
        hole_xy = self._draw_hole(options.pop("hole", "fixed"), hole_rng)
        offset = options.pop("peg_offset", None)
        if options:
            raise PihError(f"unknown reset options {sorted(options)}; use 'hole' and 'peg_offset'")
        h = self.config.start_half_size
        drawn = start_rng.uniform(-h, h, size=2)  # drawn even when given: streams stay aligned
        if offset is None:
            offset = drawn
        s = self.config.scene
        tip = np.array([hole_xy[0], hole_xy[1], s.platform_height + self.config.start_height])
        tip[:2] += self._check_offset(offset, tip)
        mujoco.mj_resetData(self.model, self.data)
        self.model.body_pos[self._platform] = [hole_xy[0], hole_xy[1], 0.0]
        if tilt_rng is not None:
            self._draw_tilt(tilt_rng)
        self._hole = np.array([hole_xy[0], hole_xy[1], s.platform_height])
        self._hole_xyz = tuple(self._hole.tolist())
        if self._randomizer is not None:
            self._randomizer.draw(self.model, hole_xy, s.platform_half_size, scene_rng)
        self.robot.reset(self.data, tip)
        mujoco.mj_forward(self.model, self.data)
        self._wrench = self.ft_sensor.true_wrench(self.data)
        if self._ft_chain is not None:
            self._sensed = self._ft_chain.reset(self._wrench, sensor_rng)
        self._progress = EpisodeProgress()
        self._ready = True
        return self._observation(), self._info()

    def _check_offset(self, offset: Any, tip: np.ndarray) -> np.ndarray:
        """``offset`` as a (2,) float array once it is finite and keeps the start tip in reach."""
        try:
            off = np.asarray(offset, dtype=float)
        except (TypeError, ValueError):
            off = np.full(1, np.nan)
        if off.shape != (2,) or not np.all(np.isfinite(off)):
            raise PihError("reset option peg_offset must be two finite numbers (dx, dy) in metres")
        reach = self.robot.reach()[:2]
        xy = tip[:2] + off
        if np.any(xy < reach[:, 0]) or np.any(xy > reach[:, 1]):
            raise PihError(f"reset option peg_offset {off.tolist()} puts the peg out of the robot's reach {reach.tolist()}")
        return off

    def _episode_streams(self) -> tuple[np.random.Generator | None, ...]:
        """The episode's start stream (peg offset relative to the hole), hole stream, sensor-chain
        stream, domain-randomisation stream and tilt stream.

        All are spawned from two words of ``np_random`` drawn at every reset whatever the
        options, so one reset seed gives the same relative start under ``fixed``, ``random`` and
        an explicit hole, and the same hole whether or not ``peg_offset`` is given; the last three
        are seeded by both words and a tag, so they draw nothing from ``np_random`` and change
        no other stream (each is None when its feature is off). :class:`FTNoise`'s noise goes on
        drawing from ``np_random`` itself.
        """
        words = [int(w) for w in self.np_random.integers(0, 2**63, size=2, dtype=np.int64)]
        sensor = None if self._ft_chain is None else np.random.default_rng([*words, _SENSOR_STREAM])
        scene = None if self._randomizer is None else np.random.default_rng([*words, _SCENE_STREAM])
        tilt = None if self.config.tilt_max_deg == 0 else np.random.default_rng([*words, _TILT_STREAM])
        return np.random.default_rng(words[0]), np.random.default_rng(words[1]), sensor, scene, tilt

    def _draw_tilt(self, rng: np.random.Generator) -> None:
        """Draw this episode's peg tilt (angle uniform in [0, ``tilt_max_deg``], azimuth uniform in
        [0, 360) degrees) and turn the peg body by it about the tip (``model.body_quat``)."""
        tilt = float(rng.uniform(0.0, self.config.tilt_max_deg))
        azimuth = float(rng.uniform(0.0, 360.0))
        self._tilt = (tilt, azimuth)
        self.model.body_quat[self._peg] = tilt_quat(tilt, azimuth)

    def _draw_hole(self, hole: Any, rng: np.random.Generator) -> np.ndarray:
        train = np.asarray(self.config.scene.train_hole_xy, dtype=float)
        if isinstance(hole, str):
            if hole == "fixed":
                return train
            if hole == "random":
                w = self.config.hole_workspace_half
                return train + rng.uniform(-w, w, size=2)
            raise PihError(f"unknown hole option {hole!r}; use 'fixed', 'random' or an (x, y) position")
        try:
            xy = np.asarray(hole, dtype=float)
        except (TypeError, ValueError):
            xy = np.full(1, np.nan)
        if xy.shape != (2,) or not np.all(np.isfinite(xy)):
            raise PihError("hole position must be two finite numbers (x, y) in metres")
        if np.any(np.abs(xy - train) > self.config.hole_workspace_half + 1e-9):
            raise PihError(
                f"hole position {xy.tolist()} is outside the workspace "
                f"(within {self.config.hole_workspace_half} m of {train.tolist()})"
            )
        return xy

    # ----------------------------------------------------------------- step
    def step(self, action: np.ndarray) -> tuple[dict, float, bool, bool, dict]:
        """Apply ``action`` (3,) m, the set-point change in the base frame (clipped to ``max_step``),
        for one control period. Raises ``ValueError`` (nothing integrated) for an action that is
        not three finite numbers, :class:`SimulationError` on a MuJoCo warning."""
        if not self._ready:
            raise RuntimeError("call reset() before step()")
        delta = self._validate_action(action)
        self.robot.command(self.data, delta)
        was_full = self._progress.max_depth >= self.config.outcomes.full_depth
        self._integrate()
        self._check_warnings()
        outcome = classify(self._progress, self.config.outcomes)
        terminated = is_terminal(outcome)
        reward = 1.0 if outcome is Outcome.FULL and not was_full else 0.0
        return self._observation(), reward, terminated, False, self._info()

    def _validate_action(self, action: Any) -> np.ndarray:
        try:
            a = np.asarray(action, dtype=np.float64)
        except (TypeError, ValueError) as exc:
            raise ValueError(f"action must be three numbers (dx, dy, dz in metres), got {action!r}") from exc
        if a.shape != (3,):
            raise ValueError(f"action must have shape (3,) (dx, dy, dz in metres), got {a.shape}")
        if not np.all(np.isfinite(a)):
            raise ValueError(f"action must be finite, got {a.tolist()}")
        m = self.config.max_step
        return np.minimum(np.maximum(a, -m), m)  # np.clip's bits without its Python wrapper (a hot path)

    def _integrate(self) -> None:
        """Run one control period of substeps, window by window, folding each window into the
        progress in time order and stopping after the first window that ends the episode (full
        depth reached, or the mean contact force over the stop's limit)."""
        model, data, step, history = self.model, self.data, mujoco.mj_step, self._history
        wrenches = self._wrenches
        thresholds, weight = self.config.outcomes, float(self._peg_weight[2])
        progress, end = self._progress, 0
        touched = progress.touched
        history.begin()
        for start, end in self._chunks:
            step(model, data, end - start)  # the window's substeps in C; the history keeps their readings
            if not touched and history.contact(start, end):
                touched = True
            fx, fy, fz = history.mean_force(start, end)
            force = math.hypot(fx, fy, fz - weight)
            progress = progress.update(depth=self.depth(), force=force, contact=touched, thresholds=thresholds)
            if progress.ended(thresholds):  # the first terminal event decides; physics stops there
                break
        period = history.wrenches(end, wrenches)
        self._wrench = period.mean(axis=0)
        if self._ft_chain is not None:
            self._sensed = self._ft_chain.step(period, end * self.config.scene.timestep)
        self._progress = progress

    def _check_warnings(self) -> None:
        counts = self.data.warning.number
        if counts.any():
            self._ready = False
            names = [mujoco.mjtWarning(i).name for i in np.flatnonzero(counts)]
            raise SimulationError(
                f"MuJoCo warning {', '.join(names)} at t={self.data.time:.3f}s; the episode cannot go on "
                f"(reset the environment)"
            )

    # ----------------------------------------------------------------- state
    def tip(self) -> np.ndarray:
        """Measured peg-tip position (3,), base frame, m."""
        return self.robot.tip_position(self.data)

    def depth(self) -> float:
        """Tip depth below the rim (m) while the tip is within the hole's radius of its axis, else 0."""
        x, y, z = self.tip().tolist()  # Python floats: the same IEEE arithmetic, without numpy scalars
        hx, hy, hz = self._hole_xyz
        if math.hypot(x - hx, y - hy) > self.config.scene.hole_radius:
            return 0.0
        return max(0.0, hz - z)

    def contact_force(self) -> float:
        """Magnitude of the external force on the peg now (N): the sensor's force less the weight
        (unfiltered; the protective stop uses window means, see the module docstring)."""
        return float(np.linalg.norm(self.ft_sensor.true_wrench(self.data)[:3] - self._peg_weight))

    def lateral_error(self) -> float:
        """Distance of the measured tip from the hole's axis in the horizontal plane (m)."""
        tip = self.tip()
        return math.hypot(tip[0] - self._hole[0], tip[1] - self._hole[1])

    def trace_state(self) -> dict[str, Any]:
        """What a per-step trace records besides the observation: the servo's ``setpoint`` (3,) m,
        base frame; the measured ``tip`` (3,) m (:meth:`tip`, the encoders: a compliant grip's
        deflection is not in it); ``lateral_error`` (m) and ``depth`` (m, see :meth:`depth`);
        ``contact`` (whether the peg touches anything now); ``contact_force`` (N, the last control
        period's mean wrench less the weight, the filtered reading)."""
        return {
            "setpoint": self.robot.setpoint(self.data), "tip": self.tip(), "lateral_error": self.lateral_error(),
            "depth": self.depth(), "contact": bool(self.data.ncon > 0),
            "contact_force": float(np.linalg.norm(self._wrench[:3] - self._peg_weight)),
        }

    @property
    def peg_tilt(self) -> tuple[float, float]:
        """This episode's peg tilt ``(angle, azimuth)`` in degrees (the axis leans ``angle`` from
        vertical towards ``azimuth``, about +z from +x, base frame): drawn at reset under
        ``tilt_max_deg``, else the scene's fixed tilt."""
        return self._tilt

    @property
    def hole_position(self) -> np.ndarray:
        """Hole centre at the rim (3,), base frame, m."""
        return self._hole.copy()

    @property
    def progress(self) -> EpisodeProgress:
        """The episode's progress so far (max depth, peak force, contact, stop), what the outcome is decided from."""
        return self._progress

    def _phase(self) -> str:
        if self._progress.max_depth > self.config.outcomes.entry_depth:
            return "insert"
        return "align" if self._progress.touched else "approach"

    def _observation(self) -> dict:
        wrench = self._wrench if self._ft_chain is None else self._sensed
        obs = {
            "ft": self.ft_sensor.measure(wrench, self.np_random).astype(np.float32),
            "ee": self.tip().astype(np.float32),
        }
        if self.config.observe_image:
            obs["image"] = self.wrist_image()
        return obs

    def wrist_image(self) -> np.ndarray:
        """The wrist camera's frame of the current state, (S, S, 3) uint8, with the camera effects
        of the domain randomisation (exposure, white balance, fresh pixel noise) when it is on:
        what an observation's ``image`` is (also used to replay a traced episode's look)."""
        if self._wrist is None:
            self._wrist = wrist_camera(self.model, self.config.scene.image_size)
        image = self._wrist.render(self.data)
        return image if self._randomizer is None else self._randomizer.camera(image)

    def _info(self) -> dict:
        return {
            "outcome": classify(self._progress, self.config.outcomes).value,
            "paper_outcome": paper_grade(self._progress, self.config.outcomes),
            "protective_stop": self._progress.aborted,
            "depth": self.depth(),
            "peak_force": self._progress.peak_force,
            "hole_position": self._hole.copy(),
            "phase": self._phase(),
        }

    # ----------------------------------------------------------------- render
    def render(self) -> np.ndarray | None:
        """The outside view (video_size, video_size, 3) uint8 in ``rgb_array`` mode."""
        if self.render_mode != "rgb_array":
            return None
        if self._outside is None:
            self._outside = outside_camera(self.model, self.config.video_size)
        return self._outside.render(self.data)

    def __getstate__(self) -> dict:
        """What ``copy.deepcopy`` and ``pickle`` keep: everything but the renderers (an OpenGL
        context belongs to its process and thread; a copy makes its own on its first frame) and
        the window history's views into ``data.history`` (a copy would read the frozen readings
        of its last period: no contact, no protective stop)."""
        state = dict(self.__dict__)
        state.update(_wrist=None, _outside=None, _history=None)
        return state

    def __setstate__(self, state: dict) -> None:
        """Restore a copy: it continues the episode as the original would, bit for bit."""
        self.__dict__.update(state)
        self._history = PeriodHistory(self.model, self.data)

    def close(self) -> None:
        """Release the renderers and close the env."""
        for cam in (self._wrist, self._outside):
            if cam is not None:
                cam.close()
        self._wrist = self._outside = None
        super().close()
