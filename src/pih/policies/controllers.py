"""The paper's controllers as a table of input keys and encoders, and the networks built from it.

A controller is a :class:`~pih.policies.registry.ControllerSpec` (the table is in
:mod:`pih.policies.registry`): whether it sees the image feature f^I (512-d, from
:mod:`pih.policies.encoders`), which low-dimensional keys it concatenates raw, and which go
through a small feature MLP (2 layers -> 60, ReLU) first. Per-key inputs are encoded and then
concatenated (robomimic's ObservationEncoder); the head is 2 fully connected layers
(``HEAD_HIDDEN`` = 256 units, ReLU) to the 3-d action. Adding a controller is one
:func:`register_controller` call.

| name                 | head input                         | width |
| -------------------- | ---------------------------------- | ----- |
| ``resnet``           | f^I                                | 512   |
| ``resnet+ee``        | f^I ++ ee                          | 515   |
| ``resnet+ft``        | f^I ++ ft                          | 518   |
| ``resnet+ee+ft``     | f^I ++ ee ++ ft                    | 521   |
| ``resnet+ee-feat``   | f^I ++ MLP(ee) -> 60               | 572   |
| ``resnet+ft-feat``   | f^I ++ MLP(ft) -> 60               | 572   |
| ``resnet+ee+ft-feat``| f^I ++ MLP(ee ++ ft) -> 60         | 572   |
| ``eef``              | ee (the paper's "EEf")             | 3     |

With ``chunk`` H > 1 (``pih train --chunk H``, ACT-style) the head's last layer is H times as
wide and the network returns the next H actions (B, H, 3) metres instead of one (B, 3); every
action goes through the same action normaliser. H = 1 builds exactly today's network (same
shapes, same initial weights from the same seed). Execution of a chunk: :mod:`pih.policies.chunking`.

Units: ``ee`` in metres (peg tip, base frame), ``ft`` in N and N*m (sensor frame), actions in
metres (base frame). Every network normalises internally with train-split statistics held as
buffers (:class:`Normalizer`): raw units in, metres out.
"""

from __future__ import annotations

import torch
from torch import nn

from pih.policies.concat_linear import concat_linear
from pih.policies.conditioning import RangeClip, check_conditioning
from pih.policies.encoders import ImageEncoder
from pih.policies.registry import (  # noqa: F401 - re-exported: the table lives beside the networks
    ACTION_DIM, FEATURE_DIM, FEATURE_WIDTH, LOW_DIM_KEYS, ControllerSpec, controller_names, get_controller,
    register_controller,
)

HEAD_HIDDEN = 256
"""Hidden width of the 2-layer head."""


class Normalizer(nn.Module):
    """Per-dimension affine normalisation ``(x - mean) / std`` with its statistics as buffers."""

    def __init__(self, dim: int) -> None:
        super().__init__()
        self.register_buffer("mean", torch.zeros(dim))
        self.register_buffer("std", torch.ones(dim))

    def fit(self, x: torch.Tensor, floor: float) -> None:
        """Set the statistics from samples ``x`` (N, dim); std is clamped to at least ``floor``."""
        x = x.double()
        self.mean.copy_(x.mean(0).float())
        self.std.copy_(x.std(0, unbiased=False).clamp_min(floor).float())

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """``(x - mean) / std`` of ``x`` (B, dim), in ``x``'s units before, unitless after."""
        return (x - self.mean) / self.std

    def inverse(self, y: torch.Tensor) -> torch.Tensor:
        """Inverse of :meth:`forward`: ``y * std + mean`` (B, dim), back in the original units."""
        return y * self.std + self.mean


STD_FLOORS: dict[str, float] = {"image": 1e-3, "ft": 1e-3, "ee": 1e-5, "action": 1e-5}
"""Smallest standard deviation used per input (units of the input: feature, N, m, m)."""


def mlp(widths: list[int], final_relu: bool = False) -> nn.Sequential:
    """Fully connected layers of the given widths with ReLU between (and optionally after)."""
    layers: list[nn.Module] = []
    for i, (a, b) in enumerate(zip(widths[:-1], widths[1:])):
        layers.append(nn.Linear(a, b))
        if i < len(widths) - 2 or final_relu:
            layers.append(nn.ReLU())
    return nn.Sequential(*layers)


class ControllerNet(nn.Module):
    """Everything after the image encoder: ``(f^I, ft, ee)`` in raw units -> action (B, 3) metres,
    or the chunk of the next ``chunk`` actions (B, H, 3) metres when ``chunk`` > 1.

    ``feat`` (B, 512) is the encoder's output, ``ft`` (B, 6) N and N*m, ``ee`` (B, 3) metres;
    inputs the spec does not use may be None. Normalisation buffers are set by :meth:`fit_normalizers`.
    """

    def __init__(self, spec: ControllerSpec, hidden: int = HEAD_HIDDEN, input_conditioning: str = "none",
                 chunk: int = 1) -> None:
        super().__init__()
        if chunk < 1:
            raise ValueError(f"chunk must be >= 1, not {chunk}")
        self.spec = spec
        self.chunk = chunk
        """Actions per prediction (H); 1: one action (B, 3), the paper's head."""
        self.input_conditioning = check_conditioning(input_conditioning)
        self.norms = nn.ModuleDict({k: Normalizer(LOW_DIM_KEYS[k]) for k in spec.raw + spec.features})
        self.clips = (nn.ModuleDict({k: RangeClip(LOW_DIM_KEYS[k]) for k in spec.raw + spec.features})
                      if input_conditioning == "clip" else None)
        """Per low-dimensional key, the clamp to the train split's normalised range
        (:mod:`pih.policies.conditioning`); None for the paper's recipe."""
        if spec.image:
            self.norms["image"] = Normalizer(FEATURE_DIM)
        self.norms["action"] = Normalizer(ACTION_DIM)
        width_in = sum(LOW_DIM_KEYS[k] for k in spec.features)
        self.feature_mlp = mlp([width_in, FEATURE_WIDTH, FEATURE_WIDTH], final_relu=True) if spec.features else None
        self.head = mlp([spec.head_input_width, hidden, ACTION_DIM * chunk])

    def fit_normalizers(self, data: dict[str, torch.Tensor]) -> None:
        """Set the buffers from train-split tensors: ``image`` (N, 512) features, ``ft``, ``ee``,
        ``action`` (N, 3) metres; only the keys this controller normalises are read."""
        with torch.no_grad():
            for key, norm in self.norms.items():
                norm.fit(data[key], STD_FLOORS[key])
            for key, clip in (self.clips or {}).items():
                clip.fit(self.norms[key](data[key].float()))

    def forward(self, feat: torch.Tensor | None, ft: torch.Tensor | None, ee: torch.Tensor | None) -> torch.Tensor:
        """Action (B, 3) m, base frame (a chunked head: (B, H, 3)) from raw inputs: image features
        ``feat`` (B, 512), ``ft`` (B, 6) N, N*m, ``ee`` (B, 3) m; None for an input the controller does not read."""
        return self.forward_normalized(self.normalize_inputs({"image": feat, "ft": ft, "ee": ee}))

    def forward_normalized(self, inputs: dict[str, torch.Tensor | None]) -> torch.Tensor:
        """:meth:`forward` after :meth:`normalize_inputs`: ``inputs`` are its output (``image``,
        ``ft``, ``ee``, normalised, None where unused), for a caller that normalises a whole split
        once (training on cached features: the same elementwise ops, so the same bits)."""
        parts = [inputs["image"]] if self.spec.image else []
        parts += [inputs[k] for k in self.spec.raw]
        if self.feature_mlp is not None:
            low = torch.cat([inputs[k] for k in self.spec.features], dim=-1)
            parts.append(self.feature_mlp(low))
        out = self.head[1:](concat_linear(parts, self.head[0]))
        if self.chunk > 1:  # (B, H * 3) -> (B, H, 3): a_t .. a_{t+H-1}
            out = out.reshape(*out.shape[:-1], self.chunk, ACTION_DIM)
        return self.norms["action"].inverse(out)

    def normalize_inputs(self, inputs: dict[str, torch.Tensor | None]) -> dict[str, torch.Tensor | None]:
        """``image``, ``ft``, ``ee`` through their normalisers, then (input conditioning) the
        low-dimensional ones through their clamps; keys the spec does not read become None."""
        out = {k: self.norms[k](v) if k in self.norms and v is not None else None for k, v in inputs.items()}
        for key, clip in (self.clips or {}).items():
            if out[key] is not None:
                out[key] = clip(out[key])
        return out


class PolicyModule(nn.Module):
    """The whole controller from raw observations: uint8 image (B, 60, 60, 3), ft (B, 6) float32
    (N, N*m), ee (B, 3) float32 (m) -> action (B, 3) metres, base frame (a chunked head: the
    chunk (B, H, 3)).

    The signature is the same for every controller (what ONNX export sees); inputs the controller
    does not use are ignored (``encoder`` is None when it does not see the image).
    """

    def __init__(self, spec: ControllerSpec, encoder: ImageEncoder | None, net: ControllerNet) -> None:
        super().__init__()
        if spec.image != (encoder is not None):
            raise ValueError("an image encoder is needed exactly when the controller sees the image")
        self.spec = spec
        self.encoder = encoder
        self.net = net

    def forward(self, image: torch.Tensor, ft: torch.Tensor, ee: torch.Tensor) -> torch.Tensor:
        """Action (B, 3) m, base frame (a chunked head: (B, H, 3)) from raw observations: ``image``
        (B, 60, 60, 3) uint8, ``ft`` (B, 6) float32 N, N*m, ``ee`` (B, 3) float32 m; unused inputs ignored."""
        feat = self.encoder(image) if self.encoder is not None else None
        return self.net(feat, ft, ee)


def build_net(spec: ControllerSpec, seed: int, hidden: int = HEAD_HIDDEN, input_conditioning: str = "none",
              chunk: int = 1) -> ControllerNet:
    """A :class:`ControllerNet` whose initial weights are drawn from torch seed ``seed``
    (the caller's global RNG state is left untouched)."""
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        return ControllerNet(spec, hidden, input_conditioning, chunk)
