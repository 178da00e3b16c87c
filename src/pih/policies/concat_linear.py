"""A linear layer over concatenated inputs that computes input gradients only for the parts that need them.

A controller's head reads ``f^I ++ MLP(ee, ft)`` (:mod:`pih.policies.controllers`): 512 columns of
frozen image features beside 60 columns from the trained feature MLP. Autograd's ``linear`` of
the concatenation computes the gradient of the whole (B, 572) input, then the concatenation's
backward throws the 512 image columns away: a (B, 256) x (256, 572) product of which 90 % is
never used, about 0.45 ms of a ``-feat`` controller's 3.5 ms training step at batch 256 on the
2-core VM.

:func:`concat_linear` does the same forward (``F.linear`` of ``torch.cat(parts)``, the same call
and so the same numbers) and in the backward computes each part's input gradient from its own
columns of the weight, only for parts that require it; the weight and bias gradients are the
products autograd's ``addmm`` backward computes. Where every part or no part needs a gradient
(fine-tuning the encoder; inference; ONNX export and tracing, which never see the custom
function) it is plain ``F.linear`` of the concatenation.

Bit-for-bit: the output and the weight, bias and needed input gradients equal autograd's with
this torch's MKL (``tests/test_concat_linear.py`` compares them on the head's shapes and a whole
``-feat`` controller's gradients), so training gives the same weights as before the layer existed.
"""

from __future__ import annotations

from typing import Sequence

import torch
from torch import nn


class _ConcatLinear(torch.autograd.Function):
    """``F.linear(cat(parts, -1), weight, bias)`` with input gradients only for parts that need them."""

    @staticmethod
    def forward(ctx, weight: torch.Tensor, bias: torch.Tensor, *parts: torch.Tensor) -> torch.Tensor:
        x = torch.cat(parts, dim=-1)
        ctx.save_for_backward(x, weight)
        ctx.widths = [p.shape[-1] for p in parts]
        return nn.functional.linear(x, weight, bias)

    @staticmethod
    def backward(ctx, grad: torch.Tensor):
        x, weight = ctx.saved_tensors
        # autograd's addmm backward for linear(x, W, b) = addmm(b, x, W.t()): W.t() is stored
        # column-major, so its gradient is grad.t() @ x (then transposed back), the bias's the column sum
        grad_weight = grad.t().mm(x) if ctx.needs_input_grad[0] else None
        grad_bias = grad.sum(0) if ctx.needs_input_grad[1] else None
        # one row goes through MKL's matrix-vector kernel, whose sums depend on the matrix's width:
        # there the whole product is taken and sliced, as autograd does (B > 1 matches slice by slice)
        full = grad.mm(weight) if grad.shape[0] == 1 else None
        grads, start = [], 0
        for i, width in enumerate(ctx.widths):
            if not ctx.needs_input_grad[2 + i]:
                grads.append(None)
            else:
                grads.append(full[:, start:start + width] if full is not None
                             else grad.mm(weight[:, start:start + width]))
            start += width
        return (grad_weight, grad_bias, *grads)


def concat_linear(parts: Sequence[torch.Tensor], layer: nn.Linear) -> torch.Tensor:
    """``layer(torch.cat(parts, -1))`` (B, out) for 2-d ``parts`` (B, w_i); in training, input
    gradients flow only to the parts that require them (see the module docstring)."""
    wants = [p.requires_grad for p in parts]
    if len(parts) == 1 or not torch.is_grad_enabled() or all(wants) or not any(wants) or parts[0].dim() != 2:
        return layer(parts[0] if len(parts) == 1 else torch.cat(parts, dim=-1))
    return _ConcatLinear.apply(layer.weight, layer.bias, *parts)
