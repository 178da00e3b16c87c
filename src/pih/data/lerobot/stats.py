"""Feature statistics in LeRobot's ``stats.json`` form: min, max, mean, std, count and quantiles.

Every statistic is exact over the frames it covers (LeRobot 0.4 estimates quantiles from
histograms and averages per-episode quantiles; here the values are kept, or for uint8 images
their per-channel histogram, which gives exact quantiles too). Quantiles interpolate linearly
between order statistics (``numpy.quantile``'s default); ``std`` is the population standard
deviation (``ddof=0``), as LeRobot's.

- A vector feature of D values per frame gets statistics of shape (D,); a scalar feature (1,).
- An image feature gets per-channel statistics of shape (3, 1, 1) in [0, 1] (pixel / 255).
- ``count`` is always (1,): the number of frames.
"""

from __future__ import annotations

import numpy as np

QUANTILES: dict[str, float] = {"q01": 0.01, "q10": 0.10, "q50": 0.50, "q90": 0.90, "q99": 0.99}
"""LeRobot 0.4's quantile keys and levels."""
STAT_KEYS: tuple[str, ...] = ("min", "max", "mean", "std", "count", *QUANTILES)
PIXEL_LEVELS = 256


def vector_stats(values: np.ndarray) -> dict[str, np.ndarray]:
    """Statistics over frames of ``values`` (N,) or (N, D), any numeric or bool dtype, as float64 (D,)."""
    x = np.asarray(values, dtype=np.float64).reshape(len(values), -1)
    stats = {"min": x.min(axis=0), "max": x.max(axis=0), "mean": x.mean(axis=0), "std": x.std(axis=0),
             "count": np.array([len(x)], dtype=np.int64)}
    return stats | {key: np.quantile(x, q, axis=0) for key, q in QUANTILES.items()}


def pixel_counts(images: np.ndarray) -> np.ndarray:
    """Per-channel histogram (3, 256) int64 of ``images`` (N, H, W, 3) uint8; histograms of
    several episodes add up to the histogram of all of them."""
    channels = images.reshape(-1, images.shape[-1])
    return np.stack([np.bincount(channels[:, c], minlength=PIXEL_LEVELS) for c in range(channels.shape[1])])


def image_stats(counts: np.ndarray, frames: int) -> dict[str, np.ndarray]:
    """Statistics (3, 1, 1) in [0, 1] of the pixels whose histogram is ``counts`` (3, 256); ``count`` is ``frames``."""
    levels = np.arange(counts.shape[1], dtype=np.float64)
    total = counts.sum(axis=1)
    mean = counts @ levels / total
    var = counts @ (levels ** 2) / total - mean ** 2
    seen = [np.flatnonzero(c) for c in counts]
    stats = {"min": np.array([s[0] for s in seen], dtype=np.float64),
             "max": np.array([s[-1] for s in seen], dtype=np.float64),
             "mean": mean, "std": np.sqrt(np.maximum(var, 0.0))}
    stats |= {key: np.array([_quantile(c, q) for c in counts]) for key, q in QUANTILES.items()}
    stats = {key: (value / (PIXEL_LEVELS - 1)).reshape(-1, 1, 1) for key, value in stats.items()}
    return stats | {"count": np.array([frames], dtype=np.int64)}


def _quantile(counts: np.ndarray, q: float) -> float:
    """``numpy.quantile(values, q)`` of the integer values 0..L-1 with histogram ``counts`` (L,)."""
    position = q * (int(counts.sum()) - 1)
    below, above = int(np.floor(position)), int(np.ceil(position))
    cumulative = np.cumsum(counts)
    low, high = np.searchsorted(cumulative, [below + 1, above + 1])
    return float(low + (position - below) * (high - low))


def to_json(stats: dict[str, dict[str, np.ndarray]]) -> dict[str, dict[str, list]]:
    """``stats.json`` content: every array as (nested) lists of Python numbers."""
    return {key: {stat: value.tolist() for stat, value in feature.items()} for key, feature in stats.items()}
