"""LeanAdam's short step is Adam's fused step, bit for bit, and it leaves every other case to Adam."""

from __future__ import annotations

import copy

import pytest
import torch

from pih.optim import LeanAdam
from pih.policies.controllers import build_net, get_controller


def _net() -> torch.nn.Module:
    return build_net(get_controller("resnet+ee+ft-feat"), seed=0)


def _grads(net: torch.nn.Module, steps: int, seed: int = 0) -> list[list[torch.Tensor | None]]:
    """Per step one gradient per parameter; the feature MLP's first weight has none every third
    step (a parameter left out of a step: Adam skips it, its step count does not move)."""
    g = torch.Generator().manual_seed(seed)
    first = next(net.feature_mlp.parameters())
    return [[None if (p is first and i % 3 == 2) else torch.randn(p.shape, generator=g) for p in net.parameters()]
            for i in range(steps)]


def _run(cls: type[torch.optim.Optimizer], grads: list[list[torch.Tensor | None]], state: dict | None = None,
         **kw) -> tuple[torch.nn.Module, torch.optim.Optimizer]:
    net = _net()
    opt = cls(net.parameters(), lr=1e-3, weight_decay=1e-4, **kw)
    if state is not None:  # a copy: load_state_dict keeps the given tensors, which the steps then change
        opt.load_state_dict(copy.deepcopy(state["opt"]))
        net.load_state_dict(state["net"])
    for i, step in enumerate(grads):
        if i == len(grads) // 2:
            for group in opt.param_groups:  # a learning-rate change mid-run (the cosine schedule does this each epoch)
                group["lr"] = 3e-4
        for p, grad in zip(net.parameters(), step):
            p.grad = None if grad is None else grad.clone()
        opt.step()
    return net, opt


def _same(a: tuple[torch.nn.Module, torch.optim.Optimizer], b: tuple[torch.nn.Module, torch.optim.Optimizer]) -> None:
    for pa, pb in zip(a[0].parameters(), b[0].parameters()):
        assert torch.equal(pa, pb)
        sa, sb = a[1].state[pa], b[1].state[pb]
        assert sa.keys() == sb.keys()
        for key in sa:
            assert torch.equal(sa[key], sb[key]), key


def test_lean_step_is_fused_adam_bit_for_bit(monkeypatch):
    grads = _grads(_net(), 30)
    adam_steps = []
    adam_step = torch.optim.Adam.step
    monkeypatch.setattr(torch.optim.Adam, "step", lambda self, *a, **k: adam_steps.append(1) or adam_step(self, *a, **k))
    lean = _run(LeanAdam, grads, fused=True)
    assert len(adam_steps) == 1  # the first step creates the state; the 29 after it take the short path
    monkeypatch.setattr(torch.optim.Adam, "step", adam_step)
    _same(lean, _run(torch.optim.Adam, grads, fused=True))
    assert int(lean[1].state[next(lean[0].feature_mlp.parameters())]["step"]) == 20  # skipped every third step


def test_a_resumed_lean_optimizer_continues_as_adam_would():
    """A checkpoint's optimizer state (Adam's format) loads into LeanAdam and the next steps take
    the short path at once: the same bits as Adam continuing from the same state."""
    grads = _grads(_net(), 24, seed=1)
    net, opt = _run(torch.optim.Adam, grads[:12], fused=True)
    state = copy.deepcopy({"net": net.state_dict(), "opt": opt.state_dict()})
    _same(_run(LeanAdam, grads[12:], state, fused=True), _run(torch.optim.Adam, grads[12:], state, fused=True))


@pytest.mark.parametrize("kw", [{"fused": True, "amsgrad": True}, {"fused": True, "maximize": True},
                                {"fused": False}, {"fused": False, "foreach": True}])
def test_what_the_short_path_does_not_cover_is_adams_own_step(kw):
    grads = _grads(_net(), 12, seed=2)
    _same(_run(LeanAdam, grads, **kw), _run(torch.optim.Adam, grads, **kw))


def test_a_closure_is_called_and_its_loss_returned():
    """With a closure (Adam's own path), the step evaluates it and returns its loss, as Adam does."""
    x = torch.randn(4, _net().head[0].in_features, generator=torch.Generator().manual_seed(3))
    results = []
    for cls in (LeanAdam, torch.optim.Adam):
        net = _net()
        opt = cls(net.parameters(), lr=1e-3, fused=True)

        def closure() -> torch.Tensor:
            opt.zero_grad()
            loss = net.head(x).pow(2).sum()
            loss.backward()
            return loss

        losses = [float(opt.step(closure)) for _ in range(3)]
        results.append((losses, [p.detach().clone() for p in net.parameters()]))
    assert results[0][0] == results[1][0] and len(set(results[0][0])) == 3  # evaluated at each step's weights
    assert all(torch.equal(a, b) for a, b in zip(results[0][1], results[1][1]))
