"""Input conditioning of the low-dimensional inputs: an unseen force saturates instead of extrapolating.

In closed loop the F/T-fed controllers meet readings far outside what the demonstrations show
(the train split's fz spans -3.4 to +0.5 N; a jammed peg reads -20 to -50 N, 13 to 34 standard
deviations out), and a ReLU network extrapolates linearly there. ``clip`` clamps every normalised
low-dimensional input (``ft``, ``ee``, raw or into the feature MLP) per dimension to the range the
train split spans, ``[min, max]`` in normalised units.

Why a clamp and not a squashing transform (tanh, soft clipping): inside the training range it is
the identity, so the controller sees exactly the inputs it was trained on and an in-distribution
rollout is unchanged (bit for bit); outside it holds the most extreme reading the data showed,
which is what the network can interpret. A tanh would bend every input, in-distribution too, and
trade the network's fit for a smoothness it does not need. The cost: differences beyond the range
vanish (20 N and 50 N read the same), which is the point.

The image feature is not clamped: it comes from the frozen encoder, whose output on closed-loop
images stays near the training features.
"""

from __future__ import annotations

import torch
from torch import nn

INPUT_CONDITIONING: tuple[str, ...] = ("none", "clip")
"""``none``: the paper's recipe; ``clip``: :class:`RangeClip` on every normalised low-dimensional input."""


class RangeClip(nn.Module):
    """Clamp a normalised input ``(B, dim)`` per dimension to ``[lo, hi]`` (buffers, set by :meth:`fit`)."""

    def __init__(self, dim: int) -> None:
        super().__init__()
        self.register_buffer("lo", torch.full((dim,), -torch.inf))
        self.register_buffer("hi", torch.full((dim,), torch.inf))

    def fit(self, z: torch.Tensor) -> None:
        """Set the range from normalised train-split samples ``z`` (N, dim)."""
        self.lo.copy_(z.min(0).values)
        self.hi.copy_(z.max(0).values)

    def forward(self, z: torch.Tensor) -> torch.Tensor:
        """``z`` (B, dim) normalised, clamped per dimension to ``[lo, hi]``."""
        return torch.minimum(torch.maximum(z, self.lo), self.hi)  # ONNX: Max, Min (per-dimension bounds)


def check_conditioning(name: str) -> str:
    """``name`` if it is one of :data:`INPUT_CONDITIONING`, else ``ValueError``."""
    if name not in INPUT_CONDITIONING:
        raise ValueError(f"input conditioning must be one of {', '.join(INPUT_CONDITIONING)}, not {name!r}")
    return name
