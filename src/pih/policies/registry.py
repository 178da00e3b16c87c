"""The table of controllers: which observation keys each reads and how (no torch needed).

A controller is a :class:`ControllerSpec`: whether it sees the image feature f^I (512-d), which
low-dimensional keys it concatenates raw, and which go through the feature MLP (-> 60) first.
The networks built from a spec are in :mod:`pih.policies.controllers`. The registry maps the
CLI's names to specs; a new controller is one :func:`register_controller` call.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from pih.errors import PihError

FEATURE_DIM = 512
"""Width of the ResNet18 image feature f^I."""

LOW_DIM_KEYS: dict[str, int] = {"ee": 3, "ft": 6}
"""Low-dimensional observation keys and their widths."""
ACTION_DIM = 3
FEATURE_WIDTH = 60
"""Output (and hidden) width of the feature MLP of the ``-feat`` controllers (the paper's 60)."""


def image_array(image: object) -> np.ndarray:
    """A policy's ``image`` input as a C-contiguous uint8 array (RGB, 0 to 255, what the env gives).
    Integers in 0 to 255 of another dtype (a list) are converted; anything else raises
    ``ValueError``: a float image would be truncated, one scaled to [0, 1] to a black frame."""
    arr = np.asarray(image)
    if arr.dtype != np.uint8 and not (arr.dtype.kind in "iu" and (arr.size == 0 or 0 <= arr.min() <= arr.max() <= 255)):
        raise ValueError(f"observation image must be uint8 RGB values 0 to 255, as the env gives it, got {arr.dtype}"
                         + (" values outside 0 to 255" if arr.dtype.kind in "iu" else
                            " (a float image would be truncated, one in [0, 1] to black)"))
    return np.ascontiguousarray(arr, dtype=np.uint8)


def low_dim_array(key: str, value: object) -> np.ndarray:
    """A policy's ``ft`` (N, N*m) or ``ee`` (m) input as a C-contiguous float32 array. A value that
    is not finite in float32 (NaN, infinite, or beyond its range) raises ``ValueError``: the network
    would turn it into a NaN action, which a robot driver may not check."""
    with np.errstate(over="ignore"):  # a float64 beyond float32's range becomes inf, refused below
        arr = np.ascontiguousarray(value, dtype=np.float32)
    if not np.isfinite(arr).all():
        rows = np.flatnonzero(~np.isfinite(arr.reshape(len(arr), -1)).all(axis=1)) if arr.ndim > 1 else []
        where = f" in row(s) {rows[:5].tolist()}" if len(rows) else ""
        raise ValueError(f"observation {key} must be finite, got NaN or infinite values{where} (a failed sensor "
                         "read?); the policy would return a NaN action")
    return arr


def observation_array(key: str, value: object, shape: tuple[int, ...]) -> np.ndarray:
    """Observation ``key`` of a batch as a policy feeds it to its network: :func:`image_array` or
    :func:`low_dim_array`, then ``ValueError`` unless its shape is ``shape`` (batch first)."""
    arr = image_array(value) if key == "image" else low_dim_array(key, value)
    if arr.shape != tuple(shape):
        raise ValueError(f"observation {key} has shape {arr.shape}, expected {tuple(shape)}")
    return arr


@dataclass(frozen=True)
class ControllerSpec:
    """One row of the controller table.

    ``image``: the head sees f^I. ``raw``: low-dim keys concatenated as they are (normalised).
    ``features``: low-dim keys concatenated, then passed through the feature MLP. Concatenation
    order is f^I, raw keys in order, then the feature MLP's output.
    """

    name: str
    image: bool
    raw: tuple[str, ...] = ()
    features: tuple[str, ...] = ()
    description: str = ""

    def __post_init__(self) -> None:
        unknown = [k for k in self.raw + self.features if k not in LOW_DIM_KEYS]
        if unknown:
            raise ValueError(f"controller {self.name!r}: unknown keys {unknown}; known: {sorted(LOW_DIM_KEYS)}")
        if len(set(self.raw + self.features)) != len(self.raw + self.features):
            raise ValueError(f"controller {self.name!r}: a key appears twice")
        if not (self.image or self.raw or self.features):
            raise ValueError(f"controller {self.name!r} has no inputs")

    @property
    def keys(self) -> tuple[str, ...]:
        """Observation keys the controller reads, in the order image, ft, ee."""
        used = set(self.raw + self.features) | ({"image"} if self.image else set())
        return tuple(k for k in ("image", "ft", "ee") if k in used)

    @property
    def goal_independent(self) -> bool:
        """True when it does not read ``ee`` (the absolute position), so can follow a moved hole."""
        return "ee" not in self.keys

    @property
    def head_input_width(self) -> int:
        """Width of the concatenated vector the head sees."""
        width = FEATURE_DIM if self.image else 0
        width += sum(LOW_DIM_KEYS[k] for k in self.raw)
        return width + (FEATURE_WIDTH if self.features else 0)

    def to_dict(self) -> dict:
        """JSON-ready dict (config.json ``controller``): the fields plus ``keys``, ``goal_independent``
        and ``head_input_width``."""
        return {"name": self.name, "image": self.image, "raw": list(self.raw), "features": list(self.features),
                "keys": list(self.keys), "goal_independent": self.goal_independent,
                "head_input_width": self.head_input_width, "description": self.description}

    @classmethod
    def from_dict(cls, d: dict) -> "ControllerSpec":
        """Inverse of :meth:`to_dict` (the derived keys are ignored)."""
        return cls(name=str(d["name"]), image=bool(d["image"]), raw=tuple(d.get("raw", ())),
                   features=tuple(d.get("features", ())), description=str(d.get("description", "")))


_REGISTRY: dict[str, ControllerSpec] = {}


def register_controller(spec: ControllerSpec) -> ControllerSpec:
    """Add a controller to the registry (names are unique); returns ``spec``."""
    if spec.name in _REGISTRY and _REGISTRY[spec.name] != spec:
        raise ValueError(f"a different controller named {spec.name!r} is already registered")
    _REGISTRY[spec.name] = spec
    return spec


def controller_names() -> tuple[str, ...]:
    """Registered controller names, in registration order."""
    return tuple(_REGISTRY)


def get_controller(name: str) -> ControllerSpec:
    """The registered spec called ``name``; :class:`PihError` listing the valid names otherwise."""
    try:
        return _REGISTRY[name]
    except KeyError:
        raise PihError(f"unknown controller {name!r}; choose one of: {', '.join(_REGISTRY)}") from None


for _spec in (
    ControllerSpec("resnet", True, description="ResNet: f^I"),
    ControllerSpec("resnet+ee", True, raw=("ee",), description="ResNet + ee raw"),
    ControllerSpec("resnet+ft", True, raw=("ft",), description="ResNet + FT raw"),
    ControllerSpec("resnet+ee+ft", True, raw=("ee", "ft"), description="ResNet + ee + FT raw"),
    ControllerSpec("resnet+ee-feat", True, features=("ee",), description="ResNet + ee features"),
    ControllerSpec("resnet+ft-feat", True, features=("ft",), description="ResNet + FT features"),
    ControllerSpec("resnet+ee+ft-feat", True, features=("ee", "ft"), description="ResNet + ee + FT features"),
    ControllerSpec("eef", False, raw=("ee",), description="EEf: ee only, the rollout model of the multi-step loss"),
):
    register_controller(_spec)
del _spec
