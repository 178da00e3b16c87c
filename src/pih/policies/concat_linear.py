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
products autograd's ``addmm`` backward computes. It is taken only where it saves work: in autograd
mode, with at least half of the columns frozen (a frozen encoder's features); everywhere else
(fine-tuning, where the image columns need their gradient; inference; autocast; TorchScript
tracing and ONNX export) it is plain ``F.linear`` of the concatenation. The backward is not
differentiable again (``create_graph=True`` through it raises).

Bit for bit: the output and the weight and bias gradients are autograd's. A trained part's input
gradient is the same dot products over the layer's outputs as autograd's, but whether MKL sums
them in the same order for a slice of the weight as for the whole depends on the kernel: on the
2-core VM (AVX-512, hidden 256, 1 to 8 threads, every batch size training uses) it is the same
bits, so training gives the weights it gave before the layer existed (``tests/test_concat_linear.py``);
with MKL's AVX2 kernels, or a hidden width of 1024 and more, the gradient can differ from
autograd's in the last bit (about 3e-7 relative), as any change of summation order would.
"""

from __future__ import annotations

from typing import Sequence

import torch
from torch import nn
from torch.autograd.function import once_differentiable


class _ConcatLinear(torch.autograd.Function):
    """``F.linear(cat(parts, -1), weight, bias)`` with input gradients only for parts that need them."""

    @staticmethod
    def forward(ctx, weight: torch.Tensor, bias: torch.Tensor | None, *parts: torch.Tensor) -> torch.Tensor:
        x = torch.cat(parts, dim=-1)
        ctx.save_for_backward(x, weight)
        ctx.widths = [p.shape[-1] for p in parts]
        return nn.functional.linear(x, weight, bias)

    @staticmethod
    @once_differentiable
    def backward(ctx, grad: torch.Tensor):
        x, weight = ctx.saved_tensors
        # autograd's addmm backward for linear(x, W, b) = addmm(b, x, W.t()): W.t() is stored
        # column-major, so its gradient is grad.t() @ x (then transposed back), the bias's the column sum
        grad_weight = grad.t().mm(x) if ctx.needs_input_grad[0] else None
        grad_bias = grad.sum(0) if ctx.needs_input_grad[1] else None
        # one row goes through MKL's matrix-vector kernel, whose sums depend on the matrix's width:
        # there the whole product is taken and sliced, as autograd does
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


def _plain_only() -> bool:
    """True where the custom function must not run: no autograd, autocast, tracing or export."""
    return (not torch.is_grad_enabled() or torch.is_autocast_enabled("cpu") or torch.is_autocast_enabled("cuda")
            or torch.jit.is_tracing() or torch.onnx.is_in_onnx_export())


def concat_linear(parts: Sequence[torch.Tensor], layer: nn.Linear) -> torch.Tensor:
    """``layer(torch.cat(parts, -1))`` (B, out) for 2-d ``parts`` (B, w_i), any units; in training
    with mostly frozen columns, input gradients flow only to the parts that require them (see the
    module docstring)."""
    if len(parts) == 1:
        return layer(parts[0])
    if _plain_only() or any(p.dim() != 2 for p in parts):  # inference returns here, before any sums
        return layer(torch.cat(parts, dim=-1))
    frozen = sum(p.shape[-1] for p in parts if not p.requires_grad)
    total = sum(p.shape[-1] for p in parts)
    if frozen == total or 2 * frozen < total:  # nothing to train, or most columns trained
        return layer(torch.cat(parts, dim=-1))
    return _ConcatLinear.apply(layer.weight, layer.bias, *parts)
