"""Frozen image encoders stored once, by content, and referenced from checkpoints by hash.

A frozen-encoder run's ``model.safetensors`` holds only what training changed (the feature MLP,
the head, the normalisation buffers, some 0.6 MB); the ResNet18 it sits on (44 MB) is written
once to an *encoder store* as ``<sha256>.safetensors`` (the hex SHA-256 of the file's bytes, so
equal weights give one file however many runs share them) and ``config.json`` references it::

    "encoder": {..., "file": "<sha256>.safetensors", "sha256": "<sha256>", "store": "../../encoders"}

``store`` is the store's path relative to the run folder when it was written (``pih reproduce``
uses ``OUT/encoders``; a plain ``pih train`` the run folder itself, so that run stays
self-contained). Loading looks for the file next to ``model.safetensors`` first, then in the
recorded store, and checks its hash: a checkpoint copied alone loads when its encoder file is
copied with it (either place), and a missing or altered file is a one-line :class:`PihError`
that names the file.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

from pih.errors import PihError
from pih.io import atomic_path

if TYPE_CHECKING:  # torch stays out of processes that only need the names (the study's driver)
    import torch

    from pih.policies.encoders import ImageEncoder

ENCODER_DIR = "encoders"
"""The encoder store's folder name inside a study folder."""
SUFFIX = ".safetensors"


@dataclass(frozen=True)
class EncoderRef:
    """Where a checkpoint's frozen encoder lives: ``sha256`` (hex, of the file's bytes) and
    ``store``, the store folder relative to the run folder ("." for the run folder itself)."""

    sha256: str
    store: str = "."

    @property
    def file(self) -> str:
        """The encoder's file name in a store: ``<sha256>.safetensors``."""
        return f"{self.sha256}{SUFFIX}"

    def to_dict(self) -> dict[str, str]:
        """The keys config.json's ``encoder`` block gains: ``file``, ``sha256``, ``store``."""
        return {"file": self.file, "sha256": self.sha256, "store": self.store}

    @classmethod
    def from_dict(cls, d: dict) -> "EncoderRef | None":
        """The reference in a config's ``encoder`` block; None for a checkpoint that holds its encoder."""
        if not isinstance(d, dict) or "sha256" not in d:
            return None
        sha, store = d["sha256"], d.get("store", ".")
        if not isinstance(sha, str) or len(sha) != 64 or any(c not in "0123456789abcdef" for c in sha):
            raise PihError(f"encoder sha256 {sha!r} in the checkpoint config is not a hex SHA-256")
        if not isinstance(store, str) or not store:
            raise PihError(f"encoder store {store!r} in the checkpoint config is not a folder path")
        return cls(sha, store)


def store_encoder(encoder: ImageEncoder, store: Path, run_dir: Path) -> EncoderRef:
    """Write ``encoder``'s weights to ``store`` as ``<sha256>.safetensors`` (unless that file is
    already there) and return the reference a run in ``run_dir`` records. Safe when several
    processes store the same encoder at once (each writes a temporary file, the rename is atomic
    and the content is the same)."""
    import hashlib

    from safetensors.torch import save

    tensors = {k: v.detach().cpu().contiguous() for k, v in encoder.state_dict().items()}
    data = save(tensors)  # no metadata: the bytes depend on the weights only
    ref = EncoderRef(hashlib.sha256(data).hexdigest(), os.path.relpath(store.resolve(), run_dir.resolve()))
    target = store / ref.file
    if not target.is_file():
        with atomic_path(target) as tmp:
            tmp.write_bytes(data)
    return ref


def encoder_path(ref: EncoderRef, run_dir: Path) -> Path:
    """The encoder file of the checkpoint in ``run_dir``: next to its model file, else in its
    store; :class:`PihError` naming the file when neither holds it or its hash is not ``ref``'s."""
    from pih.policies.encoders import file_sha256

    places = [run_dir / ref.file, run_dir / ref.store / ref.file]
    for path in dict.fromkeys(p.resolve() for p in places):
        if path.is_file():
            got = file_sha256(path)
            if got != ref.sha256:
                raise PihError(f"encoder file {path} has sha256 {got[:12]}..., but checkpoint {run_dir} expects "
                               f"{ref.sha256[:12]}...: the file was altered or replaced")
            return path
    raise PihError(f"checkpoint {run_dir} needs its frozen encoder file {ref.file}, found neither next to "
                   f"model.safetensors nor in {os.path.normpath(run_dir / ref.store)}; copy that file into the run folder")


def load_encoder_weights(ref: EncoderRef, run_dir: Path) -> dict[str, torch.Tensor]:
    """The encoder's tensors (state-dict keys of :class:`ImageEncoder`), hash-checked."""
    from safetensors.torch import load_file

    path = encoder_path(ref, run_dir)
    try:
        return load_file(str(path))
    except Exception as exc:  # noqa: BLE001 - a corrupt file is the user's to fix
        raise PihError(f"cannot read encoder file {path}: {exc}") from exc
