"""The demonstration file's names and version, and the :class:`Episode` value.

The layout (robomimic's, format version 1) is specified in ``docs/ARCHITECTURE.md``; this module
holds the names every writer and reader of it shares, so they are spelled once.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from pih.envs.outcomes import OUTCOMES
from pih.envs.peg_in_hole import PHASES

FORMAT = "pih-demos"
"""Value of the root attribute ``pih_format`` that marks a pih demonstration file."""
FORMAT_VERSION = 1
"""Version of the layout this code writes and reads."""
ENV_TYPE = 2
"""``env_args["type"]``: robomimic's EnvType.GYM_TYPE (2), the family of gym-API environments."""
SPLITS: tuple[str, ...] = ("train", "valid", "test")
"""Names of the masks under ``/mask``."""
SUCCESS = "full"
"""The outcome a demo needs to enter the masks."""

OBS_KEYS: tuple[str, ...] = ("image", "ft", "ee")
"""Observation datasets under ``/data/demo_<i>/obs``."""
STEP_KEYS: tuple[str, ...] = ("actions", "phase", "rewards", "dones")
"""Per-step datasets directly under ``/data/demo_<i>``."""
ARRAY_KEYS: tuple[str, ...] = OBS_KEYS + STEP_KEYS
"""Every per-step array of an episode, by its short name."""
OPTIONAL_KEYS: tuple[str, ...] = ("executed_actions",)
"""Per-step arrays only some episodes have, directly under ``/data/demo_<i>``: the set-point
changes the env executed when they differ from the labels (noise injection, :mod:`pih.data.noise`)."""
DEMO_ATTRS: tuple[str, ...] = ("num_samples", "outcome", "seed", "hole_position")
ROOT_ATTRS: tuple[str, ...] = (
    "pih_format", "format_version", "seed", "episodes", "hole", "env_config", "expert_config",
    "mujoco_version", "pih_version", "phase_names",
)


def dataset_path(key: str) -> str:
    """Path of the array ``key`` inside a demo group: ``obs/ee`` for ``ee``, ``actions`` for ``actions``."""
    return f"obs/{key}" if key in OBS_KEYS else key


def demo_name(index: int) -> str:
    """``demo_<index>``, robomimic's name for episode ``index`` (not zero-padded)."""
    return f"demo_{index}"


def demo_index(name: str) -> int:
    """Inverse of :func:`demo_name`."""
    return int(name.removeprefix("demo_"))


def step_dtypes(image_size: int) -> dict[str, tuple[tuple[int, ...], np.dtype]]:
    """Per-step shape (without the leading T) and dtype of every array of an episode."""
    return {
        "image": ((image_size, image_size, 3), np.dtype(np.uint8)),
        "ft": ((6,), np.dtype(np.float32)),
        "ee": ((3,), np.dtype(np.float32)),
        "actions": ((3,), np.dtype(np.float32)),
        "phase": ((), np.dtype(np.uint8)),
        "rewards": ((), np.dtype(np.float32)),
        "dones": ((), np.dtype(np.uint8)),
    }


@dataclass(frozen=True, eq=False)
class Episode:
    """One expert demonstration of ``T`` steps; row ``t`` is what the expert saw and did at step t.

    - ``image`` (T, H, W, 3) uint8: wrist camera frame o_t (H = W = 60 by default).
    - ``ft`` (T, 6) float32: wrist wrench at o_t (N, N*m), sensor frame, axes parallel to the base.
    - ``ee`` (T, 3) float32: peg-tip position at o_t, base frame, m.
    - ``actions`` (T, 3) float32: set-point change the expert commanded after observing o_t, base frame, m.
    - ``phase`` (T,) uint8: index into :data:`pih.envs.peg_in_hole.PHASES` of the expert phase
      that chose ``actions[t]``.
    - ``rewards`` (T,) float32 and ``dones`` (T,) uint8: the env's reward after ``actions[t]``, and 1
      on the last step (terminated or truncated).
    - ``outcome``: one of :data:`pih.envs.outcomes.OUTCOMES`; ``hole_position`` (3,) float64: hole
      centre at the rim, base frame, m; ``seed``: the env reset seed; ``peak_force``: N.
    """

    image: np.ndarray
    ft: np.ndarray
    ee: np.ndarray
    actions: np.ndarray
    phase: np.ndarray
    rewards: np.ndarray
    dones: np.ndarray
    outcome: str
    hole_position: np.ndarray
    seed: int
    peak_force: float = float("nan")
    executed_actions: np.ndarray | None = None
    """(T, 3) float32 m: what the env executed after o_t when noise was injected (``actions``
    stays the expert's clean label for o_t); None when every label was executed as it is."""

    @property
    def num_samples(self) -> int:
        """Number of recorded steps T."""
        return int(self.actions.shape[0])

    @property
    def phase_names(self) -> list[str]:
        """The phase label of every step as a string, (T,)."""
        return [PHASES[i] for i in self.phase]

    def arrays(self) -> dict[str, np.ndarray]:
        """The per-step arrays by short name (see :data:`ARRAY_KEYS`)."""
        return {key: getattr(self, key) for key in ARRAY_KEYS}

    def optional_arrays(self) -> dict[str, np.ndarray]:
        """The :data:`OPTIONAL_KEYS` arrays this episode has."""
        return {key: getattr(self, key) for key in OPTIONAL_KEYS if getattr(self, key) is not None}

    def check(self) -> None:
        """Raise ``ValueError`` if shapes, dtypes or labels are inconsistent, or a float array holds NaN or
        infinite values."""
        size = self.image.shape[1] if self.image.ndim == 4 else -1
        t = self.num_samples
        for key, (shape, dtype) in step_dtypes(size).items():
            arr = getattr(self, key)
            if arr.shape != (t, *shape) or arr.dtype != dtype:
                raise ValueError(f"{key} has shape {arr.shape} {arr.dtype}, expected {(t, *shape)} {dtype}")
        for key, arr in self.optional_arrays().items():
            shape, dtype = step_dtypes(size)["actions"]
            if arr.shape != (t, *shape) or arr.dtype != dtype:
                raise ValueError(f"{key} has shape {arr.shape} {arr.dtype}, expected {(t, *shape)} {dtype}")
        if t < 1:
            raise ValueError("an episode needs at least one step")
        for key, arr in {**self.arrays(), **self.optional_arrays()}.items():
            if arr.dtype.kind == "f" and not np.isfinite(arr).all():
                raise ValueError(f"{key} holds NaN or infinite values")
        if self.outcome not in OUTCOMES:
            raise ValueError(f"unknown outcome {self.outcome!r}")
        if np.any(self.phase >= len(PHASES)):
            raise ValueError("phase index out of range")
        if np.asarray(self.hole_position).shape != (3,):
            raise ValueError("hole_position must have shape (3,)")
