"""The multi-step-ahead behavioural-cloning loss (the paper's eq. 2; K = 1 is eq. 1).

For a sample at time t the controller predicts ``d_0 = delta^_t`` from o_t. The frozen EEf then
rolls the end effector forward open loop, in metres, base frame::

    ee^_1 = ee_t + d_0,   d_k = EEf(ee^_k),   ee^_{k+1} = ee^_k + d_k    (k = 1 .. K-1)

and the sample's loss is the mean over the valid steps k of ``||d_k - a_{t+k}||^2`` against the
demonstrated actions. Steps past the end of the sample's episode are masked (never padded with
made-up targets); the batch loss is the mean of the per-sample losses. Gradients reach the
controller's prediction through the EEf; the EEf's own weights get none (they are frozen by
:func:`freeze`, the rollout itself runs with autograd on).

A chunked head (``pih train --chunk H``, :mod:`pih.policies.chunking`) predicts the whole
window ``a^_t .. a^_{t+H-1}`` (B, H, 3) from o_t itself; its loss is the same per-sample mean over
the valid steps of ``||a^_{t+k} - a_{t+k}||^2`` (:func:`predicted_window` picks the window, no EEf).

Errors are measured in millimetres (``LOSS_SCALE`` = 1000 per metre), so the loss is in mm^2:
a plain rescaling of eq. 2 that keeps sub-millimetre actions at a well-conditioned size.
"""

from __future__ import annotations

from typing import Callable

import torch
from torch import nn

from pih.errors import PihError

LOSS_SCALE = 1000.0
"""Metres to the loss's length unit (mm); the loss is in mm^2."""
LOSS_UNIT = "mm^2"

RolloutModel = Callable[[torch.Tensor], torch.Tensor]
"""Maps ee (B, 3) metres to the predicted action (B, 3) metres (the EEf)."""


def freeze(module: nn.Module) -> nn.Module:
    """Put ``module`` in eval mode with no parameter gradients (it still passes gradients through)."""
    module.eval()
    for p in module.parameters():
        p.requires_grad_(False)
    return module


def rollout(first: torch.Tensor, ee: torch.Tensor, horizon: int, eef: RolloutModel | None) -> torch.Tensor:
    """Open-loop action sequence (B, K, 3) metres: ``first`` (B, 3) then ``K - 1`` EEf steps from ``ee`` (B, 3) m."""
    if horizon < 1:
        raise ValueError("horizon must be >= 1")
    if horizon > 1 and eef is None:
        raise PihError(f"a horizon of {horizon} needs the EEf model "
                       "(train --controller eef --horizon 1, then pass --eef RUN_DIR)")
    actions = [first]
    position = ee
    for _ in range(horizon - 1):
        position = position + actions[-1]
        actions.append(eef(position))
    return torch.stack(actions, dim=1)


def predicted_window(prediction: torch.Tensor, ee: torch.Tensor | None, steps: int,
                     eef: RolloutModel | None) -> torch.Tensor:
    """The predicted actions (B, ``steps``, 3) metres that the loss compares with a_t .. a_{t+steps-1}.

    ``prediction`` is a controller's output: one action (B, 3), rolled out ``steps - 1`` EEf steps
    from the measured ``ee`` (B, 3) m (:func:`rollout`, eq. 2); or a chunk (B, H, 3) of a chunked
    head, its own window: its first ``steps`` actions (``steps`` <= H; 1 gives the 1-step loss).
    """
    if prediction.dim() == 3:
        if steps > prediction.shape[1]:
            raise ValueError(f"a chunk of {prediction.shape[1]} actions has no {steps}-step window")
        return prediction[:, :steps]
    return rollout(prediction, ee, steps, eef)


def per_sample_loss(predicted: torch.Tensor, target: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Per-sample loss (B,) mm^2: mean over valid steps of the squared action error.

    ``predicted`` and ``target`` (B, K, 3) metres; ``mask`` (B, K) bool, True where step k lies
    inside the episode (``mask[:, 0]`` must be all True).
    """
    err = ((predicted - target) * LOSS_SCALE).pow(2).sum(-1)
    if err.shape[-1] == 1:  # K = 1: step 0 is always valid; the masked mean below gives these bits
        return err[:, 0]
    m = mask.to(err.dtype)
    return (err * m).sum(-1) / m.sum(-1).clamp_min(1.0)


def multi_step_loss(first: torch.Tensor, ee: torch.Tensor, target: torch.Tensor, mask: torch.Tensor,
                    eef: RolloutModel | None) -> torch.Tensor:
    """Batch loss (scalar, mm^2) of eq. 2 with horizon ``K = target.shape[1]``.

    ``first`` (B, 3) m: the controller's prediction from o_t; ``ee`` (B, 3) m: the measured
    ee_t; ``target`` (B, K, 3) m: demonstrated actions a_t .. a_{t+K-1}; ``mask`` (B, K) bool.
    """
    predicted = rollout(first, ee, target.shape[1], eef)
    return per_sample_loss(predicted, target, mask).mean()


def windows(episode_lengths: torch.Tensor, horizon: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Target indices (N, K) long and validity mask (N, K) bool for episodes stored back to back.

    Sample i (step s of an episode of length T) gets indices i .. i+K-1; step k is valid when
    ``s + k < T``. Invalid entries point at i itself (any in-range index; they are masked).
    """
    lengths = episode_lengths.long()
    starts = torch.cumsum(lengths, 0) - lengths
    step = torch.arange(int(lengths.sum())) - torch.repeat_interleave(starts, lengths)
    remaining = torch.repeat_interleave(lengths, lengths) - step  # steps left including this one
    k = torch.arange(horizon)
    mask = k[None, :] < remaining[:, None]
    base = torch.arange(len(step))[:, None]
    index = torch.where(mask, base + k[None, :], base)
    return index, mask
