"""``assert_figure``: a PNG figure decoded and checked for its size and for drawn data, not only
its magic bytes (a figure of empty axes is a valid PNG too)."""

from __future__ import annotations

from pathlib import Path

import numpy as np


def assert_figure(path: Path, size: tuple[int, int], min_data_pixels: int = 100) -> np.ndarray:
    """Decode ``path`` with matplotlib and check it is a ``size`` (width, height) pixels image with
    text and lines (over 100 distinct colours: anti-aliasing) and data drawn in colour: at least
    ``min_data_pixels`` pixels of at least 3 distinct saturated colours (axes, ticks and labels
    are grey; empty axes have none). Returns the RGB image (H, W, 3) uint8."""
    from matplotlib.image import imread

    image = imread(path)
    assert image.shape[:2] == (size[1], size[0]) and image.shape[2] in (3, 4), (path.name, image.shape)
    rgb = np.round(image[..., :3] * 255).astype(np.uint8)
    flat = rgb.reshape(-1, 3).astype(np.int64)
    colour = flat[:, 0] << 16 | flat[:, 1] << 8 | flat[:, 2]  # one integer per colour: a fast unique
    assert len(np.unique(colour)) > 100, f"{path.name}: nearly flat image"
    saturated = colour[flat.max(axis=1) - flat.min(axis=1) > 60]
    assert len(saturated) >= min_data_pixels, f"{path.name}: {len(saturated)} coloured pixels, no data drawn"
    assert len(np.unique(saturated)) >= 3, f"{path.name}: data in fewer than 3 colours"
    return rgb
