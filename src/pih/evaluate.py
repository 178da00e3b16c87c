"""Closed-loop evaluation: roll a controller out in ``pih/PegInHole-v0`` and record what happened.

How a run is organised (and why its results never depend on the number of workers):

- Episode ``i`` of an evaluation seeded ``seed`` resets its env with :func:`episode_seed` (a function
  of ``(seed, i)`` only, on a stream distinct from the demonstrations'), so it starts from the same
  peg and hole position whoever runs it.
- Episodes are cut into fixed *chunks* of ``batch`` consecutive indices. A chunk's envs are stepped
  in lockstep in one process and the policy acts on the whole chunk at once (one batched ResNet
  forward instead of ``batch`` single ones: about 2.5x the images per second on one core). Batched
  float results differ from single ones in the last bits, so the chunking is fixed by ``batch``,
  never by the worker count; workers only decide which process runs which chunk.
- Chunks run in spawned worker processes (OpenGL contexts do not survive ``fork``), one torch
  thread each: on 2 cores two single-threaded workers step envs *and* run the network in parallel,
  which beats one two-threaded process whose env stepping is serial.

The policy side is a :class:`BatchPolicy` (``act(obs batch) -> (B, 3)`` actions), built inside the
worker from a picklable :class:`PolicySource`; a checkpoint (:class:`CheckpointSource`), the scripted
expert (:class:`ExpertSource`, a privileged reference and a test double) and any callable on a batch
(:class:`StatelessPolicy`, e.g. an ONNX session) fit. A chunked head (``pih train --chunk H``) acts
through :class:`pih.policies.chunking.ChunkedPolicy`, which keeps per episode what its earlier
chunks said and so is reset at every episode's start.

The record (``docs/ARCHITECTURE.md``, "Evaluation record") is a JSON-able dict; timings live under
``timing`` only, so two runs with the same settings compare equal once it is dropped.
"""

from __future__ import annotations

import dataclasses
import os
import sys
import time
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass, field
from datetime import datetime, timezone
from pathlib import Path
from typing import TYPE_CHECKING, Any, Callable, Mapping, Protocol, Sequence, Union

import numpy as np

from pih.envs.outcomes import OUTCOMES
from pih.envs.pool import PROCESS_POOL
from pih.errors import PihError, is_integer
from pih.threads import (  # noqa: F401  (limit_threads: re-exported)
    SMALL_NETWORK_THREADS, exit_with_parent, limit_threads, thread_limit,
)

if TYPE_CHECKING:
    from pih.envs.peg_in_hole import EnvConfig

RECORD_FORMAT = "pih-eval"
RECORD_VERSION = 1
OBS_KEYS: tuple[str, ...] = ("image", "ft", "ee")

HoleOption = Union[str, tuple[float, float]]
"""``"fixed"`` (the training location), ``"random"`` (over the workspace) or an (x, y) position, m."""

_EVAL_STREAM = 0x6576616C
"""First word of the SeedSequence spawn key of evaluation episodes ("eval"); collection uses 0."""

EE_DECIMALS = 6
"""Trajectories are stored rounded to 1e-6 m (a micrometre, far below the 0.35 mm radial gap)."""

TRACE_MODES: tuple[str, ...] = ("off", "all", "failures")
"""``EvalSettings.trace``: no traces, every episode's, or every failed episode's plus the first
:data:`TRACE_SUCCESSES` full insertions (by episode index) for comparison."""
TRACE_SUCCESSES = 3
TRACE_DECIMALS = 4
"""Trace lengths are stored in mm to 1e-4 mm (0.1 micrometre), forces in N to 1e-4 N."""


# ---------------------------------------------------------------------------------------- settings
@dataclass(frozen=True)
class EvalSettings:
    """What an evaluation runs; its results are a function of these (and the policy) only."""

    episodes: int = 20
    """Number of insertions."""
    hole: HoleOption = "random"
    """Hole placement at reset: ``"fixed"``, ``"random"`` or an (x, y) position in metres."""
    seed: int = 0
    """Evaluation seed; episode ``i`` resets with :func:`episode_seed` ``(seed, i)``."""
    batch: int = 10
    """Envs stepped in lockstep per chunk (the policy's batch size). Results depend on it."""
    max_steps: int | None = None
    """Truncate episodes after this many steps; None keeps the env's time limit (150 steps)."""
    peg_offset: tuple[float, float] | None = None
    """Fixed initial tip offset (dx, dy) from the hole centre, m; None draws it per episode."""
    trace: str = "off"
    """Per-step traces in the record (:data:`TRACE_MODES`); they never change the outcomes."""

    def __post_init__(self) -> None:
        for name in ("episodes", "seed", "batch", "max_steps"):  # numpy integers as plain ones (the record is JSON)
            value = getattr(self, name)
            if value is None and name == "max_steps":
                continue
            if not is_integer(value):
                raise PihError(f"invalid eval setting: {name} must be an integer, got {value!r}")
            object.__setattr__(self, name, int(value))
        if self.trace not in TRACE_MODES:
            raise PihError(f"invalid eval setting: trace {self.trace!r}; use one of {', '.join(TRACE_MODES)}")
        if self.episodes < 1:
            raise PihError(f"invalid eval setting: episodes must be >= 1, got {self.episodes}")
        if int(self.seed) < 0:
            raise PihError(f"invalid eval setting: seed must be >= 0, got {self.seed}")
        if self.batch < 1:
            raise PihError(f"invalid eval setting: batch must be >= 1, got {self.batch}")
        if self.max_steps is not None and self.max_steps < 1:
            raise PihError(f"invalid eval setting: max_steps must be >= 1, got {self.max_steps}")
        if isinstance(self.hole, str) and self.hole not in ("fixed", "random"):
            raise PihError(f"invalid eval setting: hole {self.hole!r}; use fixed, random or an (x, y) position")

    def to_dict(self) -> dict:
        """JSON-ready dict (the record's ``settings``): ``hole`` and ``peg_offset`` as lists of metres."""
        d = dataclasses.asdict(self)
        d["hole"] = self.hole if isinstance(self.hole, str) else [float(v) for v in self.hole]
        d["peg_offset"] = None if self.peg_offset is None else [float(v) for v in self.peg_offset]
        return d


def episode_seed(seed: int, index: int) -> int:
    """Env reset seed (a uint32) of evaluation episode ``index`` under evaluation seed ``seed``."""
    ss = np.random.SeedSequence(entropy=int(seed), spawn_key=(_EVAL_STREAM, int(index)))
    return int(ss.generate_state(1, dtype=np.uint32)[0])


def chunks(episodes: int, batch: int) -> list[range]:
    """Episode indices cut into consecutive chunks of ``batch`` (the last may be shorter)."""
    return [range(start, min(start + batch, episodes)) for start in range(0, episodes, batch)]


# ---------------------------------------------------------------------------------------- policies
class BatchPolicy(Protocol):
    """A controller acting on a batch of observations from envs stepped in lockstep."""

    keys: tuple[str, ...]
    """Observation keys it reads (a subset of ``image``, ``ft``, ``ee``)."""

    def reset(self, episode: int, obs: Mapping[str, np.ndarray], info: Mapping[str, Any]) -> None:
        """Episode ``episode`` starts with ``obs`` / ``info`` (stateless policies ignore this)."""

    def act(self, obs: Mapping[str, np.ndarray], episodes: Sequence[int]) -> np.ndarray:
        """Actions ``(B, 3)`` (m, base frame) for stacked observations ``obs[key]`` ``(B, ...)``
        of the running ``episodes`` (B indices, same order)."""


@dataclass
class StatelessPolicy:
    """A :class:`BatchPolicy` from a plain callable: stacked observations -> ``(B, 3)`` actions."""

    fn: Callable[[Mapping[str, np.ndarray]], np.ndarray]
    keys: tuple[str, ...] = OBS_KEYS

    def reset(self, episode: int, obs: Mapping[str, np.ndarray], info: Mapping[str, Any]) -> None:
        """Nothing: the policy keeps no state between steps."""
        pass

    def act(self, obs: Mapping[str, np.ndarray], episodes: Sequence[int]) -> np.ndarray:
        """``fn(obs)``: actions (B, 3) m, base frame, for the stacked observations."""
        return np.asarray(self.fn(obs))


class PolicySource(Protocol):
    """A picklable recipe for a policy; :meth:`load` runs inside the process that rolls out."""

    def describe(self) -> str:
        """What to record as ``checkpoint``."""

    def name(self) -> str:
        """The controller's name (``resnet+ft``, ``expert``, ...)."""

    def env_config(self) -> EnvConfig:
        """The environment the policy was made for (a checkpoint's dataset env config)."""

    def goal_independent(self) -> bool:
        """Whether it can act without knowing where the hole is (no ``ee`` input)."""

    def keys(self) -> tuple[str, ...]:
        """Observation keys the policy reads (checked against the env before rolling out)."""

    def load(self) -> BatchPolicy:
        """Build the policy (loads weights; called once per worker)."""

    # Optional: ``training_seed() -> int | None``, the seed the policy was trained with (the record's
    # ``training_seed``, by which ``pih compare`` pairs records); a source without it records None.


class _ExpertPolicy:
    """The scripted expert, one instance per running episode, with the privileged hole position."""

    keys = ("ft", "ee")

    def __init__(self, config: Any) -> None:
        self._config = config
        self._experts: dict[int, Any] = {}

    def reset(self, episode: int, obs: Mapping[str, np.ndarray], info: Mapping[str, Any]) -> None:
        from pih.expert import ScriptedExpert

        expert = ScriptedExpert(self._config, max_step=float(info["max_step"]))
        expert.reset(obs, np.asarray(info["hole_position"]))
        self._experts[episode] = expert

    def act(self, obs: Mapping[str, np.ndarray], episodes: Sequence[int]) -> np.ndarray:
        rows = [{k: v[i] for k, v in obs.items()} for i in range(len(episodes))]
        return np.stack([self._experts[e].act(row)[0] for e, row in zip(episodes, rows)])


@dataclass(frozen=True)
class ExpertSource:
    """The scripted expert as a policy: the privileged reference (it is told the hole position)."""

    config: Any = None
    """An :class:`pih.expert.ExpertConfig`; None for the default."""
    env: Any = None
    """The :class:`EnvConfig` to evaluate in; None for the default."""

    def describe(self) -> str:
        """``expert`` (the record's ``checkpoint``)."""
        return "expert"

    def name(self) -> str:
        """``expert``."""
        return "expert"

    def env_config(self) -> EnvConfig:
        """``env``, or the default :class:`EnvConfig`."""
        from pih.envs.peg_in_hole import EnvConfig

        return self.env or EnvConfig()

    def goal_independent(self) -> bool:
        """False: the expert is told the hole position."""
        return False

    def keys(self) -> tuple[str, ...]:
        """The observation keys the expert reads (``ft``, ``ee``)."""
        return _ExpertPolicy.keys

    def load(self) -> BatchPolicy:
        """The scripted expert of ``config`` as a :class:`BatchPolicy`, one expert per episode."""
        from pih.expert import ExpertConfig

        return _ExpertPolicy(self.config or ExpertConfig())


class _CheckpointPolicy:
    """A loaded :class:`pih.policies.policy.Policy` with a one-action head acting on batches (stateless)."""

    def __init__(self, policy: Any, keys: tuple[str, ...]) -> None:
        self._act = policy.fast_actions()  # oneDNN's frozen encoder path, as the training features
        self.keys = keys

    def reset(self, episode: int, obs: Mapping[str, np.ndarray], info: Mapping[str, Any]) -> None:
        pass

    def act(self, obs: Mapping[str, np.ndarray], episodes: Sequence[int]) -> np.ndarray:
        return np.asarray(self._act(dict(obs)))


@dataclass(frozen=True)
class CheckpointSource:
    """A run folder written by ``pih train`` (``config.json`` + ``model.safetensors``)."""

    run_dir: Path

    def describe(self) -> str:
        """The run folder's path (the record's ``checkpoint``)."""
        return str(self.run_dir)

    def _config(self) -> dict:
        return read_checkpoint_config(self.run_dir)

    def name(self) -> str:
        """The controller's name in the run's config.json."""
        return str(_spec(self._config()).get("name", "unknown"))

    def keys(self) -> tuple[str, ...]:
        """The observation keys the checkpoint's controller reads."""
        return _spec_keys(_spec(self._config()))

    def env_config(self) -> EnvConfig:
        """The env config the checkpoint was trained in (config.json ``env_config``)."""
        return checkpoint_env_config(self.run_dir, self._config())

    def training_seed(self) -> int | None:
        """The seed it was trained with (config.json ``train_config.seed``); None where not recorded."""
        return recorded_seed(self._config().get("train_config"))

    def goal_independent(self) -> bool:
        """Whether the controller reads no ``ee`` (config.json's spec says; older configs: its keys)."""
        spec = _spec(self._config())
        if "goal_independent" in spec:
            return bool(spec["goal_independent"])
        return "ee" not in self.keys()

    def load(self) -> BatchPolicy:
        """The checkpoint on oneDNN's frozen encoder path; a chunked head through its chunk executor."""
        from pih.policies.chunking import ChunkedPolicy
        from pih.policies.policy import Policy

        policy = Policy.load(self.run_dir)
        if policy.chunking.size > 1:
            return ChunkedPolicy(policy.fast_actions(), self.keys(), policy.chunking)
        return _CheckpointPolicy(policy, self.keys())


def read_checkpoint_config(run_dir: Path) -> dict:
    """A run folder's ``config.json``; :class:`PihError` when the folder is not a checkpoint."""
    from pih.io import read_json

    run_dir = Path(run_dir)
    if run_dir.is_file():
        raise PihError(f"checkpoint {run_dir} is a file; pass a run folder written by `pih train`")
    if not run_dir.is_dir():
        raise PihError(f"checkpoint {run_dir} does not exist; pass a run folder written by `pih train`")
    if not (run_dir / "config.json").is_file():
        raise PihError(f"{run_dir} is not a checkpoint (no config.json); pass a run folder written by `pih train`")
    config = read_json(run_dir / "config.json", "checkpoint config")
    if not isinstance(config, dict):
        raise PihError(f"checkpoint config {run_dir / 'config.json'} is not a JSON object")
    return config


def recorded_seed(train_config: Any) -> int | None:
    """``train_config["seed"]`` of a checkpoint's (or an exported file's) recorded training settings
    as an int; None where there is none."""
    from pih.errors import is_integer

    seed = train_config.get("seed") if isinstance(train_config, Mapping) else None
    return int(seed) if is_integer(seed) else None


def _spec(config: Mapping[str, Any]) -> dict:
    """The controller spec recorded in a run's config.json (``ControllerSpec.to_dict()``)."""
    spec = config.get("controller")
    return dict(spec) if isinstance(spec, Mapping) else {}


def _spec_keys(spec: Mapping[str, Any]) -> tuple[str, ...]:
    keys = spec.get("keys") or OBS_KEYS
    return tuple(k for k in OBS_KEYS if k in keys)


def checkpoint_env_config(run_dir: Path, config: Mapping[str, Any]) -> EnvConfig:
    """The env config a checkpoint was trained in; :class:`PihError` when it is missing or foreign."""
    from pih.envs.peg_in_hole import EnvConfig

    env = config.get("env_config")
    if isinstance(env, str):
        import json

        env = json.loads(env)
    if not isinstance(env, Mapping):
        raise PihError(f"checkpoint {run_dir} records no env_config; it was not written by this version of pih train")
    try:
        return EnvConfig.from_dict(dict(env))
    except TypeError as exc:
        raise PihError(f"checkpoint {run_dir} has an env config this version does not know ({exc}); retrain it") from exc


# ---------------------------------------------------------------------------------------- env
def make_env(env_config: EnvConfig, keys: Sequence[str], video: bool) -> Any:
    """``pih/PegInHole-v0`` for a policy reading ``keys``; the wrist image is not rendered when
    neither the policy nor a video needs it (the physics and noise are unchanged)."""
    import gymnasium as gym

    import pih  # noqa: F401  (registers the env)
    from pih.envs import ENV_ID

    return gym.make(ENV_ID, config=_env_config_for(env_config, keys, video), render_mode=_render_mode(video))


def _env_config_for(env_config: EnvConfig, keys: Sequence[str], video: bool) -> EnvConfig:
    if "image" not in keys and not video:
        return dataclasses.replace(env_config, observe_image=False)
    return env_config


def _render_mode(video: bool) -> str | None:
    return "rgb_array" if video else None


def check_compatible(trained: EnvConfig, target: EnvConfig, keys: Sequence[str], what: str) -> None:
    """Raise :class:`PihError` when ``target``'s observation spaces differ from ``trained``'s for ``keys``."""
    from pih.envs.peg_in_hole import PegInHoleEnv

    envs = PegInHoleEnv(trained), PegInHoleEnv(target)
    want, have = (env.observation_space for env in envs)
    for env in envs:
        env.close()
    for key in keys:
        a, b = want.spaces.get(key), have.spaces.get(key)
        if a is None or b is None or a.shape != b.shape or a.dtype != b.dtype:
            shape_a = None if a is None else tuple(a.shape)
            shape_b = None if b is None else tuple(b.shape)
            raise PihError(
                f"{what} does not match the environment: observation {key!r} is {shape_a} for the checkpoint "
                f"but {shape_b} in the env; evaluate it in the env config it was trained in"
            )


# ---------------------------------------------------------------------------------------- records
@dataclass
class EpisodeRecord:
    """One insertion: outcome (one of :data:`pih.envs.outcomes.OUTCOMES`), the paper's grade of it
    (``paper_outcome``, one of :data:`pih.envs.outcomes.PAPER_GRADES`) and whether the protective
    stop tripped, steps taken, final tip depth below the rim (m), peak contact force (N), hole
    position (3,) m, the measured tip trajectory ``ee`` (steps + 1, 3), m, base frame (initial
    observation first), and the per-step ``trace`` when one was kept (:data:`TRACE_COLUMNS`)."""

    episode: int
    seed: int
    outcome: str
    paper_outcome: str
    protective_stop: bool
    steps: int
    depth: float
    peak_force: float
    hole_position: list[float]
    ee: list[list[float]]
    trace: dict | None = None

    def to_dict(self) -> dict:
        """JSON-ready dict (one entry of the record's ``episodes``); ``trace`` only when one was kept."""
        d = dataclasses.asdict(self)
        if d["trace"] is None:
            del d["trace"]
        return d


def summarize(outcomes: Sequence[str], paper_outcomes: Sequence[str] | None = None,
              stops: Sequence[bool] | None = None) -> dict:
    """``{"n", "counts", "percent"}`` over ``outcomes``, every outcome class present as a key; with
    ``paper_outcomes`` also ``"paper": {"counts", "percent"}`` over the paper's grades and, with
    ``stops``, ``"paper"["protective_stop"]`` (count of episodes the stop ended)."""
    from pih.envs.outcomes import PAPER_GRADES

    def tally(values: Sequence[str], classes: Sequence[str]) -> tuple[dict, dict]:
        counts = {o: sum(1 for x in values if x == o) for o in classes}
        return counts, {o: (100.0 * c / len(values) if values else 0.0) for o, c in counts.items()}

    counts, percent = tally(outcomes, OUTCOMES)
    out: dict[str, Any] = {"n": len(outcomes), "counts": counts, "percent": percent}
    if paper_outcomes is not None:
        pc, pp = tally(paper_outcomes, PAPER_GRADES)
        out["paper"] = {"counts": pc, "percent": pp}
        if stops is not None:
            out["paper"]["protective_stop"] = int(sum(bool(x) for x in stops))
    return out


TRACE_COLUMNS: dict[str, str] = {
    "tip": "(T+1, 3) mm, base frame: the measured peg tip (the encoders' ee; a compliant grip's deflection not in it)",
    "setpoint": "(T+1, 3) mm, base frame: the servo's set-point",
    "ft": "(T+1, 6) N, N*m: the F/T observation the policy saw",
    "depth": "(T+1,) mm below the rim while within the hole's radius of its axis, else 0",
    "lateral_error": "(T+1,) mm: horizontal distance of the tip from the hole axis",
    "contact": "(T+1,) 0/1: the peg touches something",
    "contact_force": "(T+1,) N: period-mean contact force (sensor less weight)",
    "commanded": "(T, 3) mm: the policy's action before the env's clip",
    "applied": "(T, 3) mm: the set-point change the servo made (after the clip and reach limits)",
}
"""What a trace holds, column by column (row ``t`` is after step ``t``; row 0 after reset)."""


def _mm(v: Any) -> list[float] | float:
    a = np.round(np.asarray(v, dtype=float) * 1000.0, TRACE_DECIMALS)
    return a.tolist()


def _trace_row(env: Any, obs: Mapping[str, np.ndarray]) -> dict:
    state = env.unwrapped.trace_state()
    return {"tip": _mm(state["tip"]), "setpoint": _mm(state["setpoint"]),
            "ft": np.round(np.asarray(obs["ft"], dtype=float), TRACE_DECIMALS).tolist(),
            "depth": _mm(state["depth"]), "lateral_error": _mm(state["lateral_error"]),
            "contact": int(state["contact"]), "contact_force": round(state["contact_force"], TRACE_DECIMALS)}


def _append_trace(trace: dict, row: Mapping[str, Any]) -> None:
    for k, v in row.items():
        trace.setdefault(k, []).append(v)


def _prune_traces(records: list[EpisodeRecord], mode: str) -> None:
    """Under ``failures`` keep every failed episode's trace and the first successes' only."""
    if mode != "failures":
        return
    kept = 0
    for r in sorted(records, key=lambda r: r.episode):
        if r.outcome == "full":
            kept += 1
            if kept > TRACE_SUCCESSES:
                r.trace = None


# ---------------------------------------------------------------------------------------- rollout
@dataclass
class _Slot:
    """One running episode of a chunk."""

    env: Any
    episode: int
    seed: int
    obs: dict
    info: dict
    ee: list = field(default_factory=list)
    frames: list = field(default_factory=list)
    trace: dict | None = None
    steps: int = 0
    done: bool = False

    def record(self) -> EpisodeRecord:
        return EpisodeRecord(
            episode=self.episode, seed=self.seed, outcome=str(self.info["outcome"]),
            paper_outcome=str(self.info["paper_outcome"]), protective_stop=bool(self.info["protective_stop"]),
            steps=self.steps, depth=float(self.info["depth"]), peak_force=float(self.info["peak_force"]),
            hole_position=[float(v) for v in self.info["hole_position"]], ee=self.ee, trace=self.trace,
        )


def _reset_options(settings: EvalSettings) -> dict:
    options: dict[str, Any] = {"hole": settings.hole if isinstance(settings.hole, str) else tuple(settings.hole)}
    if settings.peg_offset is not None:
        options["peg_offset"] = tuple(settings.peg_offset)
    return options


def _ee_row(obs: Mapping[str, np.ndarray]) -> list[float]:
    return [round(float(v), EE_DECIMALS) for v in obs["ee"]]


def _start(env: Any, episode: int, settings: EvalSettings, policy: BatchPolicy, video: bool) -> _Slot:
    seed = episode_seed(settings.seed, episode)
    obs, info = env.reset(seed=seed, options=_reset_options(settings))
    info = {**info, "max_step": env.unwrapped.config.max_step}
    policy.reset(episode, obs, info)
    slot = _Slot(env=env, episode=episode, seed=seed, obs=obs, info=info, ee=[_ee_row(obs)])
    if settings.trace != "off":
        slot.trace = {}
        _append_trace(slot.trace, _trace_row(env, obs))
    if video:
        slot.frames.append(_video_frame(env, obs))
    return slot


def _stack(slots: Sequence[_Slot], keys: Sequence[str]) -> dict[str, np.ndarray]:
    return {k: np.stack([s.obs[k] for s in slots]) for k in keys}


class PolicyOutputError(PihError, ValueError):
    """The policy returned actions the environment cannot take (wrong shape, NaN or infinite):
    a checkpoint or exported file whose weights are not finite, or one made for another task.
    A :class:`PihError` (one line from the CLI) and a ``ValueError`` (what the env would raise)."""


def _check_actions(actions: np.ndarray, running: Sequence[_Slot]) -> np.ndarray:
    """``actions`` as a (B, 3) float32 array once it has that shape and finite values, else
    :class:`PolicyOutputError` naming the first bad episode (nothing is integrated)."""
    n = len(running)
    actions = np.asarray(actions, dtype=np.float32)
    if actions.shape != (n, 3):
        raise PolicyOutputError(f"policy returned actions of shape {actions.shape}, expected ({n}, 3)")
    finite = np.isfinite(actions).all(axis=1)
    if not finite.all():
        slot = running[int(np.flatnonzero(~finite)[0])]
        raise PolicyOutputError(
            f"policy returned the non-finite action {actions[~finite][0].tolist()} in episode {slot.episode} "
            f"at step {slot.steps + 1}; its weights are probably not finite (diverged): retrain or re-export it")
    return actions


def _advance(slot: _Slot, action: np.ndarray, max_steps: int | None, video: bool) -> None:
    before = slot.env.unwrapped.robot.setpoint(slot.env.unwrapped.data) if slot.trace is not None else None
    obs, _, terminated, truncated, info = slot.env.step(action)
    slot.steps += 1
    slot.obs, slot.info = obs, {**slot.info, **info}
    slot.ee.append(_ee_row(obs))
    if slot.trace is not None:
        after = slot.env.unwrapped.robot.setpoint(slot.env.unwrapped.data)
        _append_trace(slot.trace, {**_trace_row(slot.env, obs), "commanded": _mm(action), "applied": _mm(after - before)})
    if video:
        slot.frames.append(_video_frame(slot.env, obs))
    slot.done = bool(terminated or truncated or (max_steps is not None and slot.steps >= max_steps))


def run_chunk(
    policy: BatchPolicy, env_config: EnvConfig, episodes: Sequence[int], settings: EvalSettings,
    video_dir: Path | None = None, on_episode: Callable[[EpisodeRecord], None] | None = None,
) -> list[EpisodeRecord]:
    """Roll out ``episodes`` (indices) in lockstep, one env each, in this process.

    Every step the running episodes' observations are stacked ``(B, ...)`` and ``policy`` returns
    ``(B, 3)`` actions. Returns the records in episode order; videos go to ``video_dir``. The envs
    come from, and go back to, this process's :mod:`pih.envs.pool` (about 30 ms each to build).
    """
    video = video_dir is not None
    config, mode = _env_config_for(env_config, policy.keys, video), _render_mode(video)
    envs = PROCESS_POOL.take(config, mode, len(episodes), lambda: make_env(env_config, policy.keys, video))
    try:
        slots = [_start(env, ep, settings, policy, video) for env, ep in zip(envs, episodes)]
        while running := [s for s in slots if not s.done]:
            actions = _check_actions(policy.act(_stack(running, policy.keys), [s.episode for s in running]), running)
            for slot, action in zip(running, actions):
                _advance(slot, action, settings.max_steps, video)
                if slot.done:
                    _finish(slot, video_dir, on_episode)
        records = [s.record() for s in slots]
    except BaseException:
        for env in envs:  # a chunk that failed half-way gives nothing back
            env.close()
        raise
    PROCESS_POOL.give(config, mode, envs)
    return records


def _finish(slot: _Slot, video_dir: Path | None, on_episode: Callable[[EpisodeRecord], None] | None) -> None:
    if video_dir is not None:
        fps = slot.env.metadata.get("render_fps", 20)
        write_video(Path(video_dir) / f"episode_{slot.episode:03d}_{slot.info['outcome']}", slot.frames, fps)
        slot.frames = []
    if on_episode is not None:
        on_episode(slot.record())


# ---------------------------------------------------------------------------------------- video
def _video_frame(env: Any, obs: Mapping[str, np.ndarray]) -> np.ndarray:
    """Outside view (S, S, 3) and the wrist view scaled up to S (nearest), side by side: (S, 2S, 3)."""
    outside = env.render()
    size = outside.shape[0]
    wrist = obs["image"]
    scale = max(1, size // wrist.shape[0])
    big = np.repeat(np.repeat(wrist, scale, axis=0), scale, axis=1)
    canvas = np.zeros((size, size, 3), dtype=np.uint8)
    h, w = min(size, big.shape[0]), min(size, big.shape[1])
    top, left = (size - h) // 2, (size - w) // 2
    canvas[top:top + h, left:left + w] = big[:h, :w]
    return np.concatenate([outside, canvas], axis=1)


def video_format() -> str:
    """``mp4`` when an ffmpeg writer is installed (``imageio-ffmpeg``), else ``gif``."""
    try:
        import imageio_ffmpeg  # noqa: F401

        return "mp4"
    except ImportError:
        return "gif"


def write_video(stem: Path, frames: Sequence[np.ndarray], fps: float) -> Path:
    """Write ``frames`` (each (H, W, 3) uint8) to ``stem.mp4`` or ``stem.gif`` atomically."""
    import imageio.v3 as iio

    from pih.io import atomic_path

    ext = video_format()
    path = Path(str(stem) + f".{ext}")
    with atomic_path(path) as tmp:
        if ext == "mp4":
            iio.imwrite(tmp, np.stack(frames), extension=".mp4", fps=fps)
        else:
            iio.imwrite(tmp, np.stack(frames), extension=".gif", duration=1000.0 / fps, loop=0)
    return path


# ---------------------------------------------------------------------------------------- workers
_WORKER: dict[str, Any] = {}
"""The policy loaded in a worker process (set by :func:`_init_worker`, in workers only)."""


def _init_worker(source: PolicySource, parent: int) -> None:
    exit_with_parent(parent)
    limit_threads(SMALL_NETWORK_THREADS)
    try:
        _WORKER["policy"] = source.load()
    except Exception as exc:  # noqa: BLE001 - re-raised by the first chunk, as itself
        _WORKER["error"] = exc  # raising here would only break the pool, hiding the message
    limit_threads(SMALL_NETWORK_THREADS)  # torch is imported by now if the policy uses it


def _worker_chunk(env_config: EnvConfig, episodes: list[int], settings: EvalSettings,
                  video_dir: Path | None) -> list[EpisodeRecord]:
    if "error" in _WORKER:
        raise _WORKER["error"]
    return run_chunk(_WORKER["policy"], env_config, episodes, settings, video_dir)


def _spawn_pool(workers: int, source: PolicySource) -> ProcessPoolExecutor:
    import multiprocessing as mp

    return ProcessPoolExecutor(max_workers=workers, mp_context=mp.get_context("spawn"),
                               initializer=_init_worker, initargs=(source, os.getpid()))


def _run_in_process(source: PolicySource, env_config: EnvConfig, settings: EvalSettings,
                    video_dir: Path | None, tick: Callable[[int], None]) -> list[EpisodeRecord]:
    with thread_limit(SMALL_NETWORK_THREADS):
        policy = source.load()
        records: list[EpisodeRecord] = []
        for chunk in chunks(settings.episodes, settings.batch):
            records += run_chunk(policy, env_config, list(chunk), settings, video_dir, lambda r: tick(1))
        return records


def _run_in_pool(source: PolicySource, env_config: EnvConfig, settings: EvalSettings, workers: int,
                 video_dir: Path | None, tick: Callable[[int], None]) -> list[EpisodeRecord]:
    parts = chunks(settings.episodes, settings.batch)
    with _spawn_pool(min(workers, len(parts)), source) as pool:
        futures = [pool.submit(_worker_chunk, env_config, list(c), settings, video_dir) for c in parts]
        for future in as_completed(futures):
            tick(len(future.result()))
        return [r for f in futures for r in f.result()]


# ---------------------------------------------------------------------------------------- evaluate
def resolve_hole(hole: HoleOption | None, source: PolicySource) -> HoleOption:
    """``"auto"``/None -> the paper's protocol: ``random`` for goal-independent policies, else ``fixed``."""
    if hole is None or hole == "auto":
        return "random" if source.goal_independent() else "fixed"
    return hole


def evaluate(
    source: PolicySource, settings: EvalSettings = EvalSettings(), *, workers: int = 1,
    env_config: EnvConfig | None = None, video_dir: Path | None = None, progress: bool = False,
) -> dict:
    """Run ``settings.episodes`` closed-loop insertions of ``source``'s policy; return the record.

    ``env_config`` (default: the policy's own) must give the observation spaces the policy was
    trained with, else :class:`PihError`. ``workers`` > 1 runs chunks in spawned processes; the
    record is identical for every worker count.
    """
    trained = source.env_config()
    target = env_config or trained
    keys = _source_keys(source)
    if env_config is not None:
        check_compatible(trained, target, keys, f"checkpoint {source.describe()}")
    started, t0 = datetime.now(timezone.utc), time.perf_counter()
    with _ProgressBar(settings.episodes, progress, source.name()) as tick:
        try:
            if workers <= 1 or len(chunks(settings.episodes, settings.batch)) == 1:
                records = _run_in_process(source, target, settings, video_dir, tick)
            else:
                records = _run_in_pool(source, target, settings, workers, video_dir, tick)
        except PolicyOutputError as exc:
            raise PolicyOutputError(f"{source.describe()}: {exc}") from exc
    _prune_traces(records, settings.trace)
    return _record(source, settings, target, records, {
        "started_at": started.isoformat(timespec="seconds"), "wall_s": round(time.perf_counter() - t0, 3),
        "workers": max(1, workers),
    })


def _training_seed(source: PolicySource) -> int | None:
    seed = getattr(source, "training_seed", None)  # optional: the expert and older sources have none
    return seed() if callable(seed) else None


def _source_keys(source: PolicySource) -> tuple[str, ...]:
    keys = getattr(source, "keys", None)  # optional for sources written before keys() was asked for
    return tuple(keys()) if callable(keys) else OBS_KEYS


def _record(source: PolicySource, settings: EvalSettings, env_config: EnvConfig,
            records: Sequence[EpisodeRecord], timing: dict) -> dict:
    from pih.provenance import provenance

    return {
        "format": RECORD_FORMAT, "format_version": RECORD_VERSION,
        "checkpoint": source.describe(), "policy": source.name(), "training_seed": _training_seed(source),
        "goal_independent": source.goal_independent(),
        "hole": settings.to_dict()["hole"], "seed": settings.seed,
        "settings": settings.to_dict(), "env_config": env_config.to_dict(),
        "episodes": [r.to_dict() for r in records],
        "summary": summarize([r.outcome for r in records], [r.paper_outcome for r in records],
                             [r.protective_stop for r in records]),
        "provenance": provenance(),  # torch's version even where only the workers import it
        "timing": timing,
    }


class _ProgressBar:
    """Context manager yielding ``tick(n)``; a tqdm bar on stderr when ``enabled``."""

    def __init__(self, total: int, enabled: bool, name: str) -> None:
        self._bar = None
        if enabled:
            from tqdm import tqdm

            self._bar = tqdm(total=total, desc=f"eval {name}", unit="ep", file=sys.stderr, leave=False)

    def __enter__(self) -> Callable[[int], None]:
        return self._bar.update if self._bar is not None else (lambda n: None)

    def __exit__(self, *exc: object) -> None:
        if self._bar is not None:
            self._bar.close()


def summary_line(record: Mapping[str, Any]) -> str:
    """One line: episodes, the percentage of every outcome, the protocol."""
    s = record["summary"]
    pct = " ".join(f"{o} {s['percent'][o]:.0f}%" for o in OUTCOMES)
    return f"{record['policy']}: {s['n']} episodes, hole {record['hole']}, seed {record['seed']}: {pct}"


def strip_timing(record: Mapping[str, Any]) -> dict:
    """The record without its ``timing`` (what two identical runs share)."""
    return {k: v for k, v in record.items() if k != "timing"}


__all__ = [
    "BatchPolicy", "CheckpointSource", "EpisodeRecord", "EvalSettings", "ExpertSource", "PolicyOutputError",
    "PolicySource", "StatelessPolicy", "check_compatible", "chunks", "episode_seed", "evaluate", "make_env",
    "run_chunk", "summarize", "summary_line", "strip_timing", "write_video",
]
