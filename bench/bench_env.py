"""Environment and rendering on one core: our control step against the bare physics + render."""

from __future__ import annotations

import gymnasium as gym
import numpy as np

import pih  # noqa: F401  (first: picks the GL backend before MuJoCo loads, registers the env)
import mujoco
from pih.sim.render import wrist_camera
from pih.sim.scene import build_model

from common import Figure, best_rate

EPISODES = 8

RANDOMISED_FRAME_MS = 2.0
"""Target for a domain-randomised wrist frame (the ``visual`` conditions' per-frame cost), ms."""


def _expert_episodes(env: gym.Env) -> list[tuple[int, np.ndarray]]:
    """Seeds and action sequences of a few expert episodes (the workload of collection)."""
    from pih.expert import ScriptedExpert

    episodes = []
    for seed in range(EPISODES):
        obs, info = env.reset(seed=seed)
        expert = ScriptedExpert()
        expert.reset(obs, info["hole_position"])
        actions = []
        done = False
        while not done:
            a, _ = expert.act(obs)
            actions.append(a)
            obs, _, terminated, truncated, _ = env.step(a)
            done = terminated or truncated
        episodes.append((seed, np.array(actions)))
    return episodes


def _ours(env: gym.Env, episodes: list) -> int:
    n = 0
    for seed, actions in episodes:
        env.reset(seed=seed)
        for a in actions:
            env.step(a)
        n += len(actions)
    return n


class _Bare:
    """The same physics with no env around it, on the scene's plain model (``build_model``, no
    sensor history, so the history the env's step reads its substeps from counts as the env's
    overhead), with its own wrist camera when ``image``."""

    def __init__(self, env: gym.Env, image: bool) -> None:
        self.env = env.unwrapped
        self.model = build_model(self.env.config.scene)
        self.data = mujoco.MjData(self.model)
        self.camera = wrist_camera(self.model, self.env.config.scene.image_size) if image else None

    def start(self, seed: int) -> None:
        """The env's reset state for ``seed``, copied into the plain model and data."""
        env, model, data = self.env, self.model, self.data
        env.reset(seed=seed)
        model.body_pos[:] = env.model.body_pos
        model.body_quat[:] = env.model.body_quat
        mujoco.mj_resetData(model, data)
        for name in ("qpos", "qvel", "act", "ctrl", "qfrc_applied"):
            getattr(data, name)[:] = getattr(env.data, name)
        mujoco.mj_forward(model, data)

    def close(self) -> None:
        if self.camera is not None:
            self.camera.close()


def _bare(bare: _Bare, episodes: list) -> int:
    """Set-point += action, mj_step(nstep), render: the bare physics of the same episodes."""
    model, data, camera, substeps = bare.model, bare.data, bare.camera, bare.env.config.substeps
    n = 0
    for seed, actions in episodes:
        bare.start(seed)
        for a in actions:
            data.ctrl[:] += a
            mujoco.mj_step(model, data, nstep=substeps)
            if camera is not None:
                camera.render(data)
        n += len(actions)
    return n


ROUNDS = 5
"""Alternating rounds of our step and the bare physics; each figure is its best round, so a
neighbour's burst of load slows one round of each, not the whole of one side."""


def _alternating_best(fns: list) -> list[float]:
    """Best items/s of each of ``fns`` (called in turn, ``ROUNDS`` times each)."""
    best = [0.0] * len(fns)
    for _ in range(ROUNDS):
        for i, fn in enumerate(fns):
            best[i] = max(best[i], best_rate(fn, repeats=1))
    return best


def run() -> list[Figure]:
    figs = []
    for image, label in ((True, "with image"), (False, "without image")):
        env = gym.make("pih/PegInHole-v0", observe_image=image).unwrapped
        episodes = _expert_episodes(env)
        bare_env = gym.make("pih/PegInHole-v0", observe_image=False).unwrapped
        plain = _Bare(bare_env, image)
        ours, bare = _alternating_best([lambda: _ours(env, episodes), lambda: _bare(plain, episodes)])
        plain.close()
        env.close()
        bare_env.close()
        ratio = bare / ours
        figs.append(Figure(f"env control steps/s, one core, {label}", ours, "steps/s"))
        figs.append(Figure(f"env overhead, {label} (our step time / bare)", ratio, "x", "<= 1.3", ratio <= 1.3,
                           f"bare mj_step(nstep=50){' + render' if image else ''}: {bare:.0f} steps/s; "
                           f"best of {ROUNDS} alternating rounds"))
    figs.append(_render_ms())
    figs.append(_render_ms(randomized=True))
    return figs


def _render_ms(randomized: bool = False) -> Figure:
    """One 60x60 wrist frame; ``randomized``: the domain-randomised scene (checker table,
    distractors) and the camera's image effects (gains, pixel noise) included (target < 2 ms)."""
    from pih.sim.randomize import SceneRandomizer, build_randomizable_model
    from pih.sim.scene import SceneConfig

    scene = SceneConfig()
    model = build_randomizable_model(scene) if randomized else build_model(scene)
    data = mujoco.MjData(model)
    look = SceneRandomizer(model) if randomized else None
    if look is not None:
        look.draw(model, np.asarray(scene.train_hole_xy), scene.platform_half_size, np.random.default_rng(0))
    mujoco.mj_forward(model, data)
    cam = wrist_camera(model, 60)
    n = 500

    def render() -> int:
        for _ in range(n):
            image = cam.render(data)
            if look is not None:
                look.camera(image)
        return n

    rate = best_rate(render)
    cam.close()
    ms = 1e3 / rate
    if randomized:  # the visual conditions' target: a randomised frame costs under 2 ms
        return Figure("render 60x60 wrist frame, domain randomised", ms, "ms/frame", f"< {RANDOMISED_FRAME_MS:g}",
                      ms < RANDOMISED_FRAME_MS)
    return Figure("render 60x60 wrist frame", ms, "ms/frame")
