"""Image augmentation for training: random shift (DrQ's; robomimic's ``CropRandomizer`` is another
scheme, a smaller random crop without padding and the centre crop at evaluation).

A random shift pads a wrist image by ``pad`` pixels on every side, replicating the edge pixels,
and crops a window of the original size back out at an offset drawn uniformly from
``{0, ..., 2 * pad}`` per axis (DrQ: pad 4 at 84x84; here 60x60). Offset ``pad`` gives the
image back unchanged. No padded copy is made: the crop of the replicate-padded image is the
image indexed with clamped indices, ``out[i, j] = image[clip(i + oy - pad), clip(j + ox - pad)]``,
so the numpy and torch paths below are the same arithmetic.

Two users (:mod:`pih.train`, ``pih train --augment shift``):

- a frozen encoder sees augmented images once: :func:`pih.data.features.augmented_image_features`
  caches ``copies`` shifted copies of the train split's images as features, copy ``c`` of demo
  ``i`` shifted by :func:`random_shift` under :func:`copy_rng` (the file's content hash, ``c``,
  ``pad``, ``i``), so the copies are the same for every run and seed and shared between them;
- a fine-tuned encoder sees a fresh shift per batch: :func:`random_shift_torch` on the batch,
  its offsets drawn from the training run's own torch generator.

Evaluation never augments: validation and test losses use the clean images (or features), and
a trained policy acts on the camera image as it is.
"""

from __future__ import annotations

import numpy as np
import torch

AUGMENTATIONS: tuple[str, ...] = ("none", "shift")
"""``none``: the paper's recipe; ``shift``: random shift of the training images."""
DEFAULT_COPIES = 4
"""Shifted copies of the train split a frozen-encoder run draws from (besides the clean images)."""
DEFAULT_PAD = 4
"""Pixels of replicate padding (the largest shift), DrQ's value."""
MAX_PAD = 30
"""Largest pad accepted: half the 60-pixel image."""
_STREAM_TAG = 0x5A1F7
"""First word of every copy's seed, so no other stream of the project shares it."""


def shift_offsets(n: int, pad: int, rng: np.random.Generator) -> np.ndarray:
    """Crop offsets ``(n, 2)`` int64 (row, column), each uniform in ``{0, ..., 2 * pad}``."""
    return rng.integers(0, 2 * pad + 1, size=(n, 2), dtype=np.int64)


def crop_indices(offsets: np.ndarray, height: int, width: int, pad: int) -> tuple[np.ndarray, np.ndarray]:
    """Source rows ``(n, height)`` and columns ``(n, width)`` (int64) of the crops at ``offsets``
    ``(n, 2)`` of the images replicate-padded by ``pad``: row ``r`` of crop ``k`` is image row
    ``clip(r + offsets[k, 0] - pad, 0, height - 1)``; columns likewise."""
    offsets = np.asarray(offsets, dtype=np.int64)
    rows = np.clip(offsets[:, :1] - pad + np.arange(height), 0, height - 1)
    cols = np.clip(offsets[:, 1:] - pad + np.arange(width), 0, width - 1)
    return rows, cols


def shift_images(images: np.ndarray, offsets: np.ndarray, pad: int) -> np.ndarray:
    """``images`` (N, H, W, C) cropped at ``offsets`` (N, 2) from their ``pad``-pixel replicate
    padding: a new array of the same shape and dtype."""
    n, height, width = images.shape[:3]
    rows, cols = crop_indices(offsets, height, width, pad)
    return images[np.arange(n)[:, None, None], rows[:, :, None], cols[:, None, :]]


def random_shift(images: np.ndarray, pad: int, rng: np.random.Generator) -> np.ndarray:
    """Random shift of each image of ``images`` (N, H, W, 3) uint8 by up to ``pad`` pixels per
    axis (replicate padding, random crop back to H x W): same shape and dtype, deterministic in
    ``rng`` (one :func:`shift_offsets` draw of N rows)."""
    return shift_images(images, shift_offsets(len(images), pad, rng), pad)


def random_shift_torch(images: torch.Tensor, pad: int, generator: torch.Generator) -> torch.Tensor:
    """:func:`random_shift` of a batch ``(B, H, W, 3)`` uint8 on any device, the offsets drawn
    from the CPU ``generator`` (one ``randint`` of ``(B, 2)``): the fine-tuning path."""
    offsets = torch.randint(0, 2 * pad + 1, (len(images), 2), generator=generator).numpy()
    rows, cols = (torch.from_numpy(i).to(images.device) for i in crop_indices(offsets, *images.shape[1:3], pad))
    batch = torch.arange(len(images), device=images.device)
    return images[batch[:, None, None], rows[:, :, None], cols[:, None, :]]


def copy_rng(content: str, copy: int, pad: int, demo: int) -> np.random.Generator:
    """The stream that shifts demo ``demo``'s images in cached copy ``copy`` (0-based) of the
    file whose :func:`~pih.data.hdf5.content_hash` is ``content`` (hex) at ``pad``: independent of
    the training seed, of the other demos, of how the images are batched and of the file's
    provenance attributes (git commit, import folder), so a cached copy is reproducible."""
    return np.random.default_rng(np.random.SeedSequence([_STREAM_TAG, int(content, 16), copy, pad, demo]))
