"""A trained controller loaded from its run folder, callable on raw observations.

``Policy.load(run_dir)`` reads ``config.json`` and ``model.safetensors`` (written by
:func:`pih.train.train`), and the frozen encoder file config.json references by hash
(:mod:`pih.policies.encoder_store`) and rebuilds :class:`~pih.policies.controllers.PolicyModule`, the
``torch.nn.Module`` from raw observations to actions with normalisation included:
uint8 image (B, 60, 60, 3), ft (B, 6) float32 (N, N*m), ee (B, 3) float32 (m, base frame)
-> action (B, 3) float32, metres, base frame (the set-point change the env clips to ``max_step``).
A chunked head (config.json ``chunking``, ``pih train --chunk H``) gives the chunk of the next H
actions (B, H, 3) instead; :mod:`pih.policies.chunking` executes it (``Policy.chunking`` says how).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Mapping

import numpy as np
import torch

from pih.errors import PihError
from pih.io import read_json
from pih.policies.chunking import ChunkSpec
from pih.policies.controllers import ControllerNet, ControllerSpec, LOW_DIM_KEYS, PolicyModule
from pih.policies.conditioning import check_conditioning
from pih.policies.encoders import ImageEncoder
from pih.policies.registry import observation_array

RUN_FORMAT = "pih-run"
RUN_FORMAT_VERSION = 1
CONFIG_FILE = "config.json"
MODEL_FILE = "model.safetensors"


def build_module(spec: ControllerSpec, hidden: int, net: ControllerNet | None = None,
                 input_conditioning: str = "none", chunk: int = 1, initialise: bool = True) -> PolicyModule:
    """An untrained :class:`PolicyModule` for ``spec`` (or around ``net``), in eval mode;
    ``initialise=False`` leaves the encoder's weights unset for a strict load next."""
    encoder = ImageEncoder(initialise) if spec.image else None
    net = net if net is not None else ControllerNet(spec, hidden, input_conditioning, chunk)
    return PolicyModule(spec, encoder, net).eval()


@dataclass
class Policy:
    """A loaded checkpoint: ``module`` (eval mode, CPU), its ``spec``, the run's ``config``
    (config.json as a dict) and ``env_config`` (the dataset's ``EnvConfig.to_dict()``)."""

    module: PolicyModule
    spec: ControllerSpec
    config: dict
    run_dir: Path

    @property
    def env_config(self) -> dict:
        """The environment the training data came from (compare before evaluating)."""
        return self.config["env_config"]

    @property
    def chunking(self) -> ChunkSpec:
        """The head's chunk and how to execute it (config.json ``chunking``; absent: a chunk of 1)."""
        return ChunkSpec.from_dict(self.config.get("chunking"))

    @classmethod
    def load(cls, run_dir: str | Path) -> "Policy":
        """Load a finished run folder; :class:`PihError` if it is missing, incomplete or malformed."""
        run_dir = Path(run_dir)
        if not run_dir.is_dir():
            raise PihError(f"checkpoint folder {run_dir} does not exist; pass a run folder written by "
                           "`pih train --out DIR` (or `pih reproduce`, under OUT/runs/)")
        config = read_json(run_dir / CONFIG_FILE, what="checkpoint config")
        spec, hidden, conditioning, chunking = _parse_config(config, run_dir)
        module = build_module(spec, hidden, input_conditioning=conditioning, chunk=chunking.size, initialise=False)
        _load_into(module, run_dir, config.get("encoder") or {})  # strict: every weight set
        # The camera image arrives channels-last (B, H, W, 3); keeping the weights in the same
        # memory format spares oneDNN a reorder per convolution per call (~1.8x at batch 1,
        # identical actions).
        module = module.to(memory_format=torch.channels_last)
        return cls(module.eval(), spec, config, run_dir)

    def select_action(self, obs: Mapping[str, np.ndarray]) -> np.ndarray:
        """Action (3,) float32, metres, for one observation dict (``image``, ``ft``, ``ee``);
        a chunked head's chunk (H, 3)."""
        batch = {k: np.asarray(v)[None] for k, v in obs.items()}
        return self.select_actions(batch)[0]

    def select_actions(self, obs: Mapping[str, np.ndarray]) -> np.ndarray:
        """Actions (B, 3) float32, metres, for stacked observations: ``image`` (B, 60, 60, 3)
        uint8, ``ft`` (B, 6), ``ee`` (B, 3). Only the keys the controller reads are required; an
        image that is not integers 0 to 255, or an ``ft`` or ``ee`` that is not finite, raises
        ``ValueError`` (:func:`~pih.policies.registry.image_array`, :func:`~pih.policies.registry.low_dim_array`).
        A chunked head gives its chunks (B, H, 3) (executed by :mod:`pih.policies.chunking`)."""
        image, ft, ee = _to_tensors(obs, self.spec, self._image_shape())
        with torch.inference_mode():
            return self.module(image, ft, ee).numpy().astype(np.float32, copy=False)

    def fast_actions(self) -> "Callable[[Mapping[str, np.ndarray]], np.ndarray]":
        """:meth:`select_actions` with the image encoder on oneDNN's frozen inference path
        (:func:`pih.policies.encoders.inference_encoder`, the path that computed the training
        features; checked against eager on a probe batch, eager when unavailable). Equal to
        :meth:`select_actions` to about 1e-6 relative, deterministic, about 1.3x faster on a
        lockstep batch of 20 to 50 (what evaluation runs). Checkpoints with the same encoder
        weights share one frozen function per process."""
        from pih.policies.encoders import shared_inference_encoder

        encoder = shared_inference_encoder(self.module.encoder, self._image_shape())[0] if self.spec.image else None
        net = self.module.net

        def act(obs: Mapping[str, np.ndarray]) -> np.ndarray:
            image, ft, ee = _to_tensors(obs, self.spec, self._image_shape())
            with torch.inference_mode():
                feat = encoder(image) if encoder is not None else None
                return net(feat, ft, ee).numpy().astype(np.float32, copy=False)
        return act

    def _image_shape(self) -> tuple[int, int, int]:
        size = int(self.env_config.get("scene", {}).get("image_size", 60))
        return (size, size, 3)


def _parse_config(config: object, run_dir: Path) -> tuple[ControllerSpec, int, str, ChunkSpec]:
    try:
        if config.get("format") != RUN_FORMAT:
            raise ValueError(f"format is {config.get('format')!r}, not {RUN_FORMAT!r}")
        if int(config["format_version"]) > RUN_FORMAT_VERSION:
            raise ValueError(f"format_version {config['format_version']} is newer than this pih ({RUN_FORMAT_VERSION})")
        spec = ControllerSpec.from_dict(config["controller"])
        hidden = int(config["architecture"]["hidden"])
        if hidden < 1:
            raise ValueError(f"architecture.hidden is {hidden}, not a width >= 1")
        conditioning = check_conditioning(str(config["architecture"].get("input_conditioning", "none")))
        chunking = ChunkSpec.from_dict(config.get("chunking"))  # absent before chunking: a chunk of 1
        if not isinstance(config["env_config"], dict):
            raise ValueError("env_config is not an object")
    except (AttributeError, KeyError, TypeError, ValueError) as exc:
        raise PihError(f"{run_dir / CONFIG_FILE} is not a valid pih checkpoint config "
                       f"({type(exc).__name__}: {exc})") from exc
    return spec, hidden, conditioning, chunking


def _read_weights(path: Path) -> dict[str, torch.Tensor]:
    from safetensors.torch import load_file

    if not path.is_file():
        raise PihError(f"{path} does not exist (the run did not finish; continue it with --resume)")
    try:
        return load_file(str(path))
    except Exception as exc:  # noqa: BLE001 - a corrupt file is the user's to fix
        raise PihError(f"cannot read {path}: {exc}") from exc


def _load_into(module: PolicyModule, run_dir: Path, encoder: dict) -> None:
    """Load model.safetensors into ``module``; a frozen encoder stored apart (config.json's
    ``encoder`` block references it by hash) comes from :mod:`pih.policies.encoder_store`."""
    from pih.policies.encoder_store import EncoderRef, load_encoder_weights

    weights = _read_weights(run_dir / MODEL_FILE)
    ref = EncoderRef.from_dict(encoder)
    if ref is not None and module.encoder is not None and not any(k.startswith("encoder.") for k in weights):
        weights.update({f"encoder.{k}": v for k, v in load_encoder_weights(ref, run_dir).items()})
    try:
        module.load_state_dict(weights, strict=True)
    except RuntimeError as exc:
        raise PihError(f"{run_dir / MODEL_FILE} does not match its config.json: {str(exc).splitlines()[0]}") from exc


def _to_tensors(obs: Mapping[str, np.ndarray], spec: ControllerSpec,
                image_shape: tuple[int, int, int]) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """``(image, ft, ee)`` batched tensors; keys the controller does not read default to zeros."""
    missing = [k for k in spec.keys if k not in obs]
    if missing:
        raise ValueError(f"controller {spec.name} needs observation keys {list(spec.keys)}; missing {missing}")
    batch = len(np.asarray(obs[spec.keys[0]]))
    shapes = {"image": image_shape, **{k: (w,) for k, w in LOW_DIM_KEYS.items()}}
    out = []
    for key, dtype in (("image", np.uint8), ("ft", np.float32), ("ee", np.float32)):
        if key in spec.keys:
            arr = observation_array(key, obs[key], (batch, *shapes[key]))
        else:
            arr = np.zeros((batch, *shapes[key]), dtype=dtype)
        out.append(torch.from_numpy(arr))
    return out[0], out[1], out[2]
