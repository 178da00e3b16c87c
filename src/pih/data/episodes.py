"""One expert rollout, recorded as an :class:`~pih.data.schema.Episode`, and per-episode seeds."""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np

from pih.data.noise import EpisodeNoise
from pih.data.schema import Episode
from pih.envs import ENV_ID
from pih.envs.peg_in_hole import PHASES, EnvConfig
from pih.expert import ExpertConfig, ScriptedExpert
from pih.force_expert import ForceAwareConfig, ForceAwareExpert

_EPISODE_STREAM = 0
"""First word of the SeedSequence spawn key for episode seeds (the split uses another)."""


def episode_seed(seed: int, index: int) -> int:
    """The env reset seed of episode ``index`` of a collection seeded ``seed`` (a uint32).

    It depends on ``(seed, index)`` only, never on which worker runs the episode or in what order.
    """
    ss = np.random.SeedSequence(entropy=seed, spawn_key=(_EPISODE_STREAM, index))
    return int(ss.generate_state(1, dtype=np.uint32)[0])


def make_env(env_config: EnvConfig) -> gym.Env:
    """``pih/PegInHole-v0`` with ``env_config``, wrapped as ``gymnasium.make`` does (time limit included)."""
    return gym.make(ENV_ID, config=env_config)


def make_expert(env: gym.Env, expert_config: ExpertConfig) -> ScriptedExpert | ForceAwareExpert:
    """The expert ``expert_config`` describes (a :class:`~pih.force_expert.ForceAwareConfig` gives
    the force-aware one), with the env's action limit."""
    max_step = env.unwrapped.config.max_step
    if isinstance(expert_config, ForceAwareConfig):
        return ForceAwareExpert(expert_config, max_step=max_step)
    return ScriptedExpert(expert_config, max_step=max_step)


def run_expert_episode(env: gym.Env, expert: ScriptedExpert | ForceAwareExpert, seed: int, hole: Any = "fixed",
                       noise: EpisodeNoise | None = None) -> Episode:
    """Roll out ``expert`` in ``env`` from ``reset(seed=seed, options={"hole": hole})`` until the
    episode terminates (``full`` or ``force_abort``) or is truncated by the time limit.

    Row t of the result holds observation o_t, the action the expert chose from it and that
    action's phase; the observation after the last action is not recorded. ``hole`` is
    ``"fixed"``, ``"random"`` or an (x, y) position in metres. With ``noise`` (a noisy episode of
    :mod:`pih.data.noise`) the env executes the perturbed action, the expert follows it, and the
    episode records the clean action as ``actions`` and the executed one as ``executed_actions``.
    """
    obs, info = env.reset(seed=seed, options={"hole": hole})
    expert.reset(obs, info["hole_position"])
    max_step = float(env.unwrapped.config.max_step)
    steps: list[tuple[dict, np.ndarray, int, float, bool]] = []
    executed: list[np.ndarray] = []
    done = False
    while not done:
        action, phase = expert.act(obs)
        applied = action
        if noise is not None and noise.noisy:
            applied = noise.perturb(action, max_step)
            expert.executed(applied)
        next_obs, reward, terminated, truncated, info = env.step(applied)
        done = bool(terminated or truncated)
        steps.append((obs, action, PHASES.index(phase), float(reward), done))
        executed.append(applied)
        obs = next_obs
    return _to_episode(steps, info, seed, np.stack(executed) if noise is not None and noise.noisy else None)


def _to_episode(steps: list[tuple[dict, np.ndarray, int, float, bool]], info: dict, seed: int,
                executed: np.ndarray | None = None) -> Episode:
    """Stack the recorded steps into arrays."""
    obs = [s[0] for s in steps]
    episode = Episode(
        image=np.stack([o["image"] for o in obs]).astype(np.uint8, copy=False),
        ft=np.stack([o["ft"] for o in obs]).astype(np.float32, copy=False),
        ee=np.stack([o["ee"] for o in obs]).astype(np.float32, copy=False),
        actions=np.stack([s[1] for s in steps]).astype(np.float32, copy=False),
        phase=np.array([s[2] for s in steps], dtype=np.uint8),
        rewards=np.array([s[3] for s in steps], dtype=np.float32),
        dones=np.array([s[4] for s in steps], dtype=np.uint8),
        outcome=str(info["outcome"]),
        hole_position=np.asarray(info["hole_position"], dtype=np.float64),
        seed=int(seed),
        peak_force=float(info["peak_force"]),
        executed_actions=None if executed is None else executed.astype(np.float32, copy=False),
    )
    episode.check()
    return episode
