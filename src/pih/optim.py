"""Adam's fused CPU step without the per-call Python bookkeeping around it.

``torch.optim.Adam(fused=True)`` does its arithmetic in one kernel (``torch._fused_adam_``), but
every ``step()`` first walks the parameters in Python (lazy state, sparse and complex checks,
grouping by device and dtype, scalar conversions): about 120 us of a 280 us step for a
controller head's parameters on this VM (the two kernel calls are the other 160 us), some 5 % of a
K = 1 training step. :class:`LeanAdam` is that optimizer with a shorter ``step``: it makes the
same two calls Adam's fused path makes, ``torch._foreach_add_`` on the step counts and
``torch._fused_adam_`` with the group's hyper-parameters, on the same tensors in the same order, so the parameters,
the moments and the step counts are the same bits (``tests/test_optim.py``). Everything else (a
closure, AMSGrad, ``maximize``, a tensor learning rate, a non-CPU or non-fp32 parameter, a grad
scaler's ``grad_scale`` / ``found_inf``) goes through ``torch.optim.Adam.step``.
The state dict is Adam's: checkpoints written with either load into the other.

A parameter's first step makes its state with Adam's own ``_init_group`` (zero moments, a zero
fp32 step count on the parameter's device), as Adam's step would; a resume's ``load_state_dict``
brings it instead.

``torch.optim.Optimizer`` wraps ``add_param_group`` (called by ``__init__``), ``zero_grad``,
``state_dict`` and ``load_state_dict`` in ``torch._disable_dynamo``, whose first call imports
``torch._dynamo``, and Adam's own ``step`` imports it too: about 2 s once per process on the
AVX2 VM, in every process that trains. pih never compiles an optimizer, so :class:`LeanAdam`
binds the four methods unwrapped (the same code without the compiler guard); a process that
trains with it on the short path never imports ``torch._dynamo`` (``tests/test_optim.py``).

``torch._fused_adam_`` and ``Adam._init_group`` are private; torch is pinned (2.14.1), and the
test compares the two paths bit for bit, so a torch whose op or state layout changes fails there
first.
"""

from __future__ import annotations

from typing import Callable

import torch


def _undecorated(method: Callable) -> Callable:
    """The function ``torch._disable_dynamo`` wrapped (``functools.wraps`` keeps it as ``__wrapped__``)."""
    inner = getattr(method, "__wrapped__", None)
    return inner if callable(inner) else method


class LeanAdam(torch.optim.Adam):
    """``torch.optim.Adam`` (construct it with ``fused=True``) whose ``step`` calls the fused
    kernel directly; parameters, moments and step counts bit-equal to Adam's."""

    add_param_group = _undecorated(torch.optim.Optimizer.add_param_group)
    zero_grad = _undecorated(torch.optim.Optimizer.zero_grad)
    state_dict = _undecorated(torch.optim.Optimizer.state_dict)
    load_state_dict = _undecorated(torch.optim.Optimizer.load_state_dict)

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
            if any(p.device.type != "cpu" or p.dtype != torch.float32 or p.grad.is_sparse for p in params):
                return None  # Adam's step: a state made below for an earlier group is the state it would make
            states = [self.state.get(p) for p in params]
            if not all(states):  # a parameter's first step: Adam's own state
                self._init_group(group, [], [], [], [], [], [])
                states = [self.state[p] for p in params]
            work.append((group, params, states))
        return work

    def step(self, closure: Callable[[], float] | None = None) -> float | None:  # type: ignore[override]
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
