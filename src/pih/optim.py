"""Adam's fused CPU step without the per-call Python bookkeeping around it.

``torch.optim.Adam(fused=True)`` does its arithmetic in one kernel (``torch._fused_adam_``), but
every ``step()`` first walks the parameters in Python (lazy state, sparse and complex checks,
grouping by device and dtype, scalar conversions): about 120 us of a 280 us step for a
controller head's parameters on this VM (the two kernel calls are the other 160 us), some 5 % of a
K = 1 training step. :class:`LeanAdam` is
that optimizer with a shorter ``step``: once every parameter that has a gradient has its state
(from the first step on, and after a resume's ``load_state_dict``), it makes the same two calls
Adam's fused path makes, ``torch._foreach_add_`` on the step counts and ``torch._fused_adam_``
with the group's hyper-parameters, on the same tensors in the same order, so the parameters,
the moments and the step counts are the same bits (``tests/test_optim.py``). Everything else (a
closure, AMSGrad, ``maximize``, a tensor learning rate, a non-CPU or non-fp32 parameter, a grad
scaler's ``grad_scale`` / ``found_inf``, the first step) goes through ``torch.optim.Adam.step``.
The state dict is Adam's: checkpoints written with either load into the other.

``torch._fused_adam_`` is a private op; torch is pinned (2.14.1), and the test compares the two
paths bit for bit, so a torch whose op changes fails there first.
"""

from __future__ import annotations

import torch


class LeanAdam(torch.optim.Adam):
    """``torch.optim.Adam`` (construct it with ``fused=True``) whose steady-state ``step`` calls
    the fused kernel directly; parameters, moments and step counts bit-equal to Adam's."""

    def _lean_groups(self) -> list[tuple[dict, list[torch.Tensor], list[dict]]] | None:
        """Per group with gradients, ``(group, params, states)`` when the short path applies, else None."""
        if getattr(self, "grad_scale", None) is not None or getattr(self, "found_inf", None) is not None:
            return None
        work = []
        for group in self.param_groups:
            if (not group.get("fused") or group.get("amsgrad") or group.get("maximize") or group.get("capturable")
                    or group.get("differentiable") or group.get("decoupled_weight_decay")
                    or isinstance(group["lr"], torch.Tensor)):
                return None
            params = [p for p in group["params"] if p.grad is not None]
            if not params:
                continue
            states = [self.state.get(p) for p in params]
            if any(not s or p.device.type != "cpu" or p.dtype != torch.float32 or p.grad.is_sparse
                   for p, s in zip(params, states)):
                return None
            work.append((group, params, states))
        return work

    def step(self, closure=None):  # type: ignore[override]
        """One Adam step; returns the closure's loss when one is given (that call is Adam's own)."""
        work = None if closure is not None else self._lean_groups()
        if work is None:
            return _adam_step(self, closure)
        with torch.no_grad():
            for group, params, states in work:
                steps = [s["step"] for s in states]
                beta1, beta2 = group["betas"]
                torch._foreach_add_(steps, 1)
                torch._fused_adam_(params, [p.grad for p in params], [s["exp_avg"] for s in states],
                                   [s["exp_avg_sq"] for s in states], [], steps, amsgrad=False, lr=group["lr"],
                                   beta1=float(beta1), beta2=float(beta2), weight_decay=group["weight_decay"],
                                   eps=group["eps"], maximize=False, grad_scale=None, found_inf=None)
        return None


def _adam_step(optimizer: LeanAdam, closure):
    """``torch.optim.Adam.step`` itself: once an Adam has been built, torch wraps that method
    with the step hooks and profiler range (``Optimizer.profile_hook_step``), which this class's
    own wrapped ``step`` has already run, so the wrapper is skipped here (hooks run once)."""
    step = torch.optim.Adam.step
    if getattr(step, "hooked", False):
        step = step.__wrapped__
    return step(optimizer, closure)
