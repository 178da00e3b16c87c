"""Image features of a demonstration file, computed once per (file content, encoder weights).

A frozen encoder makes every controller of the study see the same 512-d features f^I, so they
are computed in one batched pass over the file's images (``torch.inference_mode``, progress bar)
and cached on disk under ``cache_dir("features")`` as safetensors, one float32 ``(T, 512)``
tensor per demo (``demo_<i>``). The cache key is the SHA-256 of the file's bytes, the encoder's
``weights_id`` and :data:`pih.policies.encoders.ENCODER_ARCH`; a changed file or other weights
never reads stale features.

Augmented copies (``pih train --augment shift``, :mod:`pih.data.augment`) are cached beside
them, one file per copy of the train split (:func:`augmented_image_features`): the clean entry is
the same file with or without augmentation, and a run with more copies reuses the fewer ones.

Files are read through :mod:`pih.data.demos` (``open_demos`` validates them; every problem is a
one-line :class:`PihError`); :func:`read_dataset` is the trainer's one read of the arrays
(one open and validation for all three splits; ``load_split`` opens the file per split).
"""

from __future__ import annotations

import copy
import dataclasses
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Iterator, Sequence

import numpy as np
import torch

from pih.data import augment
from pih.data.demos import DemoFile, SplitArrays, open_demos
from pih.data.hdf5 import content_hash, file_identity
from pih.data.schema import SPLITS, demo_index
from pih.errors import PihError
from pih.io import locked, remove_stale, write_safetensors
from pih.paths import cache_dir
from pih.policies.encoders import (ENCODER_ARCH, EncoderWeights, ImageEncoder, InferenceFn, file_sha256,
                                   inference_encoder)
from pih.threads import torch_threads


@dataclass(frozen=True)
class Dataset:
    """What training reads from a demonstration file: its env config (``EnvConfig.to_dict()`` as
    stored, JSON types) and the requested arrays of every split (:class:`SplitArrays`)."""

    env_config: dict
    splits: dict[str, SplitArrays]


def read_dataset(path: Path, keys: Sequence[str]) -> Dataset:
    """Open (and validate) the file once and read arrays ``keys`` of the train, valid and test
    splits, each concatenated over its demos in mask order. :class:`PihError` on an empty split.

    Without images the arrays are remembered per key for the file as it is on disk (path, inode,
    size and modification time in ns): a study's worker trains one network after another on the
    same file, each controller asking for its own keys, and validating and reading its 1000 demos
    costs about 1.6 s each time; a later call opens the file only for keys not read yet. Every
    call gets its own copies of the arrays."""
    path = Path(path)
    identity = file_identity(path) if "image" not in keys else None
    if identity is None:
        return _read(path, keys)
    if _READ.get("identity") != identity:
        dataset = _read(path, keys)
        _READ.clear()  # one file's arrays at a time
        _READ.update(identity=identity, dataset=dataset)
    else:
        known = _READ["dataset"].splits[SPLITS[0]].arrays
        missing = [k for k in keys if k not in known]
        if missing:
            for name, split in _read(path, missing).splits.items():
                _READ["dataset"].splits[name].arrays.update(split.arrays)
    return _copy_dataset(_READ["dataset"], keys)


def _read(path: Path, keys: Sequence[str]) -> Dataset:
    with open_demos(path) as demos:
        return Dataset(demos.attrs["env_config"], {split: _split_arrays(demos, split, keys) for split in SPLITS})


_READ: dict[str, Any] = {}
"""The image-free arrays :func:`read_dataset` has read in this process from one file:
``identity`` (the file as it is on disk) and ``dataset`` (every key read so far)."""


def _copy_dataset(dataset: Dataset, keys: Sequence[str]) -> Dataset:
    splits = {name: dataclasses.replace(split, arrays={k: split.arrays[k].copy() for k in keys},
                                        episode=split.episode.copy(), step=split.step.copy(),
                                        starts=split.starts.copy(), demos=list(split.demos))
              for name, split in dataset.splits.items()}
    return Dataset(copy.deepcopy(dataset.env_config), splits)


def _split_arrays(demos: DemoFile, split: str, keys: Sequence[str]) -> SplitArrays:
    names = demos.split(split)
    if not names:
        raise PihError(f"{demos.path}: the {split} split is empty (collect more episodes)")
    lengths = np.array([demos.num_samples(n) for n in names], dtype=np.int64)
    starts = np.concatenate([[0], np.cumsum(lengths)]).astype(np.int64)
    arrays = {key: np.concatenate([demos.array(n, key) for n in names]) for key in keys}
    episode = np.repeat(np.array([demo_index(n) for n in names], dtype=np.int64), lengths)
    step = np.arange(int(starts[-1]), dtype=np.int64) - np.repeat(starts[:-1], lengths)
    return SplitArrays(arrays=arrays, episode=episode, step=step, starts=starts, demos=names)


def dataset_fingerprint(path: Path) -> str:
    """SHA-256 (hex) of the demonstration file's bytes."""
    return file_sha256(Path(path))


def feature_cache_path(fingerprint: str, weights: EncoderWeights) -> Path:
    """Where the features of a file with ``fingerprint`` under ``weights`` are cached."""
    return cache_dir("features") / f"{fingerprint[:24]}-{weights.weights_id}-{ENCODER_ARCH}.safetensors"


def image_features(path: Path, weights: EncoderWeights, encoder: ImageEncoder | None = None,
                   fingerprint: str | None = None, progress: bool = True,
                   batch_size: int = 256, threads: int | None = None) -> dict[str, torch.Tensor]:
    """Features f^I (T, 512) float32 of every demo in the file's masks, keyed by demo name.

    Read from the cache when present; otherwise computed with ``encoder`` (built from
    ``weights`` when None) in eval mode and written to the cache atomically. Computing holds a
    lock on the cache entry, so two processes that need the same features compute them once, and
    the holder removes what a killed earlier write left behind. ``threads``: torch threads while
    computing (None: as they are).
    """
    path = Path(path)
    fingerprint = fingerprint or dataset_fingerprint(path)
    target = feature_cache_path(fingerprint, weights)
    compute = lambda: compute_image_features(path, encoder or weights.build(), progress, batch_size)  # noqa: E731
    return _cached_features(target, compute, lambda: _cache_info(path, fingerprint, weights), threads)


def extended_image_features(base: Path, path: Path, weights: EncoderWeights, encoder: ImageEncoder | None = None,
                            progress: bool = True, threads: int | None = None) -> dict[str, torch.Tensor]:
    """Features of ``path``, a file that holds every demo of ``base`` unchanged plus new ones (a
    DAgger aggregate, :mod:`pih.dagger`): ``base``'s cached features for its demos, and only the
    new demos computed; cached under ``path``'s own fingerprint (metadata ``extends``: ``base``'s).
    A round then encodes its rollouts, not the whole file again."""
    path, base = Path(path), Path(base)
    fingerprint = dataset_fingerprint(path)
    target = feature_cache_path(fingerprint, weights)

    def compute() -> dict[str, torch.Tensor]:
        known = image_features(base, weights, encoder, progress=progress, threads=threads)
        with open_demos(path) as demos:
            new = [n for n in _masked_demos(demos) if n not in known]
        added = compute_image_features(path, encoder or weights.build(), progress, names=new) if new else {}
        return {**known, **added}

    def info() -> dict:
        return _cache_info(path, fingerprint, weights) | {"extends": dataset_fingerprint(base)}

    return _cached_features(target, compute, info, threads)


def augmented_feature_cache_path(fingerprint: str, weights: EncoderWeights, pad: int, copy: int) -> Path:
    """Where copy ``copy`` (0-based) of the train split's features, shifted by up to ``pad``
    pixels, is cached: the clean entry's name with ``-shift<pad>-copy<copy>-v2`` (v2: shifted under
    the content hash's stream; the file-bytes-keyed copies before it are never read)."""
    clean = feature_cache_path(fingerprint, weights)
    return clean.with_name(f"{clean.stem}-shift{pad}-copy{copy}-v2{clean.suffix}")


def augmented_image_features(path: Path, weights: EncoderWeights, copies: int, pad: int,
                             encoder: ImageEncoder | None = None, fingerprint: str | None = None,
                             progress: bool = True, batch_size: int = 256,
                             threads: int | None = None) -> list[dict[str, torch.Tensor]]:
    """Features (T, 512) float32 of ``copies`` randomly shifted copies of every train-split
    demo's images, keyed by demo name, one dict per copy.

    Copy ``c`` of demo ``i`` is :func:`pih.data.augment.random_shift` of its images (pad ``pad``)
    under :func:`pih.data.augment.copy_rng` (:func:`~pih.data.hdf5.content_hash`, ``c``, ``pad``,
    ``i``): the same for every run and training seed, and for every file of these demonstrations
    (provenance such as the git commit or an import's folder does not count). Each copy is its own cache entry
    (:func:`augmented_feature_cache_path`), read when present, else computed like
    :func:`image_features` (lock, atomic write; ``encoder`` built from ``weights`` once when None).
    Only the train split: evaluation sees clean features.
    """
    path = Path(path)
    fingerprint = fingerprint or dataset_fingerprint(path)
    with open_demos(path) as demos:
        names = demos.split("train")
        image_shape = tuple(demos.array(names[0], "image").shape[1:])
    built: list[tuple[ImageEncoder, InferenceFn, str]] = []  # traced and hashed once, on the first copy computed

    def compute(copy: int) -> dict[str, torch.Tensor]:
        if not built:
            module = encoder or weights.build()
            built.append((module, inference_encoder(module, image_shape)[0], content_hash(path)))
        module, inference, content = built[0]
        return compute_image_features(path, module, progress, batch_size, names=names,
                                      transform=_shifted(content, copy, pad), inference=inference,
                                      desc=f"image features, shifted copy {copy + 1}/{copies}")

    def info(copy: int) -> dict:
        record = {"name": "shift", "pad": pad, "copy": copy, "split": "train", "padding": "replicate"}
        return _cache_info(path, fingerprint, weights) | {"augmentation": record}

    return [_cached_features(augmented_feature_cache_path(fingerprint, weights, pad, c),
                             lambda c=c: compute(c), lambda c=c: info(c), threads) for c in range(copies)]


def _shifted(content: str, copy: int, pad: int) -> "ImageTransform":
    """The transform of copy ``copy``: each demo's images randomly shifted under its own stream."""
    def transform(name: str, images: np.ndarray) -> np.ndarray:
        return augment.random_shift(images, pad, augment.copy_rng(content, copy, pad, demo_index(name)))
    return transform


def _cached_features(target: Path, compute: Callable[[], dict[str, torch.Tensor]], info: Callable[[], dict],
                     threads: int | None) -> dict[str, torch.Tensor]:
    """The cache entry ``target``: read when present; else computed on ``threads`` torch threads
    (None: as they are) under a lock on ``<target>.lock`` and written with ``info()`` as metadata."""
    if not target.is_file():
        with locked(target.with_name(target.name + ".lock")):
            if not target.is_file():
                remove_stale(target)
                with torch_threads(threads):
                    features = compute()
                _save_features(target, features, info())
                return features
    from safetensors.torch import load_file

    return load_file(str(target))


def _cache_info(source: Path, fingerprint: str, weights: EncoderWeights) -> dict:
    """What a cache entry's metadata names: the dataset, the weights and what computed them."""
    from pih.provenance import provenance

    return {"dataset": str(source), "dataset_fingerprint": fingerprint, "weights": weights.spec,
            "weights_id": weights.weights_id, "arch": ENCODER_ARCH, "provenance": provenance()}


def _save_features(target: Path, features: dict[str, torch.Tensor], info: dict) -> None:
    """Write the cache entry; its metadata is one ``pih`` key of sorted JSON of ``info`` (so the
    bytes do not depend on safetensors' map order)."""
    import json

    write_safetensors(target, {k: v.contiguous() for k, v in features.items()},
                      metadata={"pih": json.dumps(info, sort_keys=True)})


def _masked_demos(demos: DemoFile) -> list[str]:
    """Every demo named in a mask, in episode order (the demos that can be trained on)."""
    names = {n for split in SPLITS for n in demos.split(split)}
    return [n for n in demos.demos if n in names]


ImageTransform = Callable[[str, np.ndarray], np.ndarray]
"""(demo name, its images (T, H, W, 3) uint8) -> images of the same shape, before encoding."""


def _image_batches(demos: DemoFile, batch_size: int, names: Sequence[str],
                   transform: ImageTransform | None = None) -> Iterator[tuple[list[tuple[str, int]], np.ndarray]]:
    """Yield ``(owners, images)``: (B, H, W, 3) uint8 batches of whole demos ``names`` (each
    through ``transform`` when given) and, per contributing demo, its name and row count."""
    owners: list[tuple[str, int]] = []
    buffer: list[np.ndarray] = []
    for name in names:
        images = demos.array(name, "image")
        images = transform(name, images) if transform is not None else images
        owners.append((name, len(images)))
        buffer.append(images)
        if sum(n for _, n in owners) >= batch_size:
            yield owners, np.concatenate(buffer)
            owners, buffer = [], []
    if buffer:
        yield owners, np.concatenate(buffer)


def compute_image_features(path: Path, encoder: ImageEncoder, progress: bool = True,
                           batch_size: int = 256, names: Sequence[str] | None = None,
                           transform: ImageTransform | None = None, inference: InferenceFn | None = None,
                           desc: str = "image features") -> dict[str, torch.Tensor]:
    """Run ``encoder`` (eval mode, inference mode, CPU) over every masked demo's images (or
    those of ``names``, each through ``transform`` when given). ``inference``: ``encoder``'s
    :func:`~pih.policies.encoders.inference_encoder` when the caller has traced it already.

    Through :func:`~pih.policies.encoders.inference_encoder` (oneDNN's frozen inference path,
    equal to eager PyTorch to ~1e-6; eager when that path is unavailable).
    """
    from tqdm import tqdm

    out: dict[str, torch.Tensor] = {}
    with open_demos(path) as demos, torch.inference_mode():
        names = _masked_demos(demos) if names is None else list(names)
        total = sum(demos.num_samples(n) for n in names)
        bar = tqdm(total=total, desc=desc, unit="img", disable=not progress, leave=False)
        encoder_fn = inference
        for owners, images in _image_batches(demos, batch_size, names, transform):
            if encoder_fn is None:  # traced at the file's image size
                encoder_fn, _ = inference_encoder(encoder, images.shape[1:])
            feats = torch.cat([encoder_fn(torch.from_numpy(chunk)) for chunk in _chunks(images, batch_size)])
            _scatter(out, owners, feats)
            bar.update(len(images))
        bar.close()
    return out


def _chunks(images: np.ndarray, size: int) -> Iterator[np.ndarray]:
    for i in range(0, len(images), size):
        yield images[i:i + size]


def _scatter(out: dict[str, torch.Tensor], owners: list[tuple[str, int]], feats: torch.Tensor) -> None:
    offset = 0
    for name, n in owners:
        out[name] = feats[offset:offset + n].clone()
        offset += n


def split_features(features: dict[str, torch.Tensor], demos: Sequence[str]) -> torch.Tensor:
    """Concatenate the cached features of ``demos`` in order: (N, 512) float32."""
    missing = [d for d in demos if d not in features]
    if missing:
        raise PihError(f"feature cache has no {missing[0]}; delete {cache_dir('features')} and retry")
    return torch.cat([features[d] for d in demos])
