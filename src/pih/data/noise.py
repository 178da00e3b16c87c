"""Noise injection into the expert's executed actions (DART, Laskey et al. 2017): recovery in the data.

A noisy demonstration executes ``a_t + e_t`` (``e_t`` zero-mean Gaussian, per-axis sigma, clipped
to the env's action limit) while it records the expert's clean action ``a_t`` for the state it saw
as the label. The expert keeps acting from what it measures (the tip position and the F/T reading)
and follows the executed set-point (:meth:`pih.expert.ScriptedExpert.executed`), so the states
drift off its own path and the labels that follow are its corrections: the demonstrations now
show how to come back.

Where things are in the file: ``actions`` are the labels (what ``pih train`` learns), the executed
actions of a noisy episode are ``/data/demo_<i>/executed_actions`` (T, 3) float32 m (absent for
an episode without noise), and the settings are the root attribute ``noise`` and
``/data`` ``env_args["pih_collection"]["noise"]`` (JSON of :class:`NoiseInjection`).

Which episodes and steps are noisy, and the noise itself, come from a random stream of their own
(the collection seed and the episode index), so a collection is the same at any worker count and
after a resume, and the env's own randomness (start, hole) is untouched.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from pih.errors import PihError

_NOISE_STREAM = 2
"""First word of the SeedSequence spawn key of the noise (episode seeds use 0, the split 1)."""


@dataclass(frozen=True)
class NoiseInjection:
    """DART settings: per-axis standard deviation ``sigma`` (m, base frame x, y, z) of the
    perturbation added to the executed set-point change, the fraction of ``episodes`` that get
    noise, and the fraction of ``steps`` of such an episode that are perturbed."""

    sigma: tuple[float, float, float] = (0.0, 0.0, 0.0)
    episodes: float = 1.0
    steps: float = 1.0

    def __post_init__(self) -> None:
        sigma = tuple(float(s) for s in self.sigma)
        object.__setattr__(self, "sigma", sigma)
        problems = [
            (len(sigma) == 3, "noise sigma needs 3 values (x, y, z)"),
            (all(np.isfinite(s) and s >= 0 for s in sigma), "noise sigma must be finite and >= 0"),
            (0 <= self.episodes <= 1, "the noisy fraction of episodes must be in [0, 1]"),
            (0 <= self.steps <= 1, "the noisy fraction of steps must be in [0, 1]"),
        ]
        for ok, message in problems:
            if not ok:
                raise PihError(f"invalid noise injection: {message}")

    @property
    def active(self) -> bool:
        """Whether any executed action can differ from its label."""
        return any(s > 0 for s in self.sigma) and self.episodes > 0 and self.steps > 0

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready dict (the file's ``noise`` attribute): sigma (3,) m and the two fractions."""
        return {"sigma": list(self.sigma), "episodes": self.episodes, "steps": self.steps}

    @classmethod
    def from_dict(cls, d: dict[str, Any] | None) -> "NoiseInjection":
        """Inverse of :meth:`to_dict`; None (a clean collection) gives no noise."""
        d = d or {}
        return cls(tuple(d.get("sigma", (0.0, 0.0, 0.0))), float(d.get("episodes", 1.0)), float(d.get("steps", 1.0)))

    @classmethod
    def from_cli(cls, sigma_mm: str, episodes: float = 1.0, steps: float = 1.0) -> "NoiseInjection":
        """From ``--noise``: one sigma in mm for every axis (``0.5``) or three (``0.5,0.5,0.2``)."""
        try:
            values = [float(v) for v in sigma_mm.split(",")]
        except ValueError:
            raise PihError(f"--noise {sigma_mm!r}: give one sigma in mm, or three as x,y,z (e.g. 0.5,0.5,0.2)") from None
        if len(values) == 1:
            values *= 3
        if len(values) != 3:
            raise PihError(f"--noise {sigma_mm!r}: give one sigma in mm, or three as x,y,z")
        return cls(tuple(v / 1000.0 for v in values), episodes, steps)


class EpisodeNoise:
    """The noise of one episode: whether it is noisy, and each step's perturbation."""

    def __init__(self, noise: NoiseInjection, collection_seed: int, index: int) -> None:
        ss = np.random.SeedSequence(entropy=int(collection_seed), spawn_key=(_NOISE_STREAM, int(index)))
        self._rng = np.random.default_rng(ss)
        self._sigma = np.asarray(noise.sigma, dtype=float)
        self._steps = noise.steps
        self.noisy = noise.active and bool(self._rng.random() < noise.episodes)

    def perturb(self, action: np.ndarray, max_step: float) -> np.ndarray:
        """The action to execute for label ``action`` (3,) m: itself, or (on a noisy step) plus
        Gaussian noise, clipped to +-``max_step`` per axis. Draws the same numbers whatever the
        action, so the noise sequence depends on the episode only."""
        step_noisy = self._rng.random() < self._steps
        e = self._rng.normal(0.0, 1.0, 3) * self._sigma
        if not (self.noisy and step_noisy):
            return np.asarray(action, dtype=np.float32)
        return np.clip(np.asarray(action, dtype=float) + e, -max_step, max_step).astype(np.float32)
