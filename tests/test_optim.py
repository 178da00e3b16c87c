"""LeanAdam's short step is Adam's fused step, bit for bit, and it leaves every other case to Adam."""

from __future__ import annotations

import copy
import subprocess
import sys
import textwrap
from collections.abc import Callable

import pytest
import torch

from pih.optim import LeanAdam
from pih.policies.controllers import build_net, get_controller

HYPER = {"lr": 1e-3, "betas": (0.8, 0.95), "eps": 1e-6, "weight_decay": 1e-4}
"""Not Adam's defaults, so a short path that ignored the group's values would differ."""


def _net(dtype: torch.dtype = torch.float32) -> torch.nn.Module:
    return build_net(get_controller("resnet+ee+ft-feat"), seed=0).to(dtype)


def _grads(net: torch.nn.Module, steps: int, seed: int = 0) -> list[list[torch.Tensor | None]]:
    """Per step one gradient per parameter; the feature MLP's first weight has none every third
    step (a parameter left out of a step: Adam skips it, its step count does not move)."""
    g = torch.Generator().manual_seed(seed)
    first = next(net.feature_mlp.parameters())
    return [[None if (p is first and i % 3 == 2) else torch.randn(p.shape, generator=g, dtype=p.dtype)
             for p in net.parameters()] for i in range(steps)]


def _groups(net: torch.nn.Module, split: bool) -> list:
    """All parameters in one group, or (``split``) three groups: the head with its own learning
    rate and decay, the feature MLP, and a group whose one parameter (not in the network) never
    has a gradient."""
    if not split:
        return list(net.parameters())
    idle = torch.nn.Parameter(torch.zeros(3))
    return [{"params": list(net.head.parameters()), "lr": 5e-4, "weight_decay": 0.0},
            {"params": list(net.feature_mlp.parameters())}, {"params": [idle]}]


def _run(cls: type[torch.optim.Optimizer], grads: list[list[torch.Tensor | None]], state: dict | None = None,
         split: bool = False, dtype: torch.dtype = torch.float32, prepare: Callable | None = None,
         **kw) -> tuple[torch.nn.Module, torch.optim.Optimizer]:
    net = _net(dtype)
    opt = cls(_groups(net, split), **{**HYPER, **kw})
    if state is not None:  # a copy: load_state_dict keeps the given tensors, which the steps then change
        opt.load_state_dict(copy.deepcopy(state["opt"]))
        net.load_state_dict(state["net"])
    if prepare is not None:
        prepare(opt)
    for i, step in enumerate(grads):
        if i == len(grads) // 2:
            for group in opt.param_groups:  # a learning-rate change mid-run (the cosine schedule does this each epoch)
                group["lr"] = group["lr"] * 0.3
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


@pytest.fixture
def adam_steps(monkeypatch) -> list[int]:
    """Counts calls of ``torch.optim.Adam.step`` (LeanAdam's fallback) while the test runs."""
    calls: list[int] = []
    adam_step = torch.optim.Adam.step
    monkeypatch.setattr(torch.optim.Adam, "step", lambda self, *a, **k: calls.append(1) or adam_step(self, *a, **k))
    return calls


@pytest.mark.parametrize("split", [False, True], ids=["one-group", "three-groups"])
def test_lean_step_is_fused_adam_bit_for_bit(split, adam_steps):
    grads = _grads(_net(), 30)
    lean = _run(LeanAdam, grads, split=split, fused=True)
    assert adam_steps == []  # the first step makes the state (Adam's _init_group) and takes the short path too
    adam_steps.clear()
    _same(lean, _run(torch.optim.Adam, grads, split=split, fused=True))
    assert int(lean[1].state[next(lean[0].feature_mlp.parameters())]["step"]) == 20  # skipped every third step


def test_a_resumed_lean_optimizer_continues_as_adam_would(adam_steps):
    """A checkpoint's optimizer state (Adam's format) loads into LeanAdam and every step after it
    takes the short path: the same bits as Adam continuing from the same state."""
    grads = _grads(_net(), 24, seed=1)
    net, opt = _run(torch.optim.Adam, grads[:12], fused=True)
    state = copy.deepcopy({"net": net.state_dict(), "opt": opt.state_dict()})
    adam_steps.clear()
    lean = _run(LeanAdam, grads[12:], state, fused=True)
    assert adam_steps == []
    _same(lean, _run(torch.optim.Adam, grads[12:], state, fused=True))


def test_adam_resumes_from_a_lean_optimizer_state():
    """The other way round: LeanAdam's state dict (Adam's format) loads into Adam, whose steps go on
    bit-equal to LeanAdam's own."""
    grads = _grads(_net(), 16, seed=4)
    net, opt = _run(LeanAdam, grads[:8], fused=True)
    state = copy.deepcopy({"net": net.state_dict(), "opt": opt.state_dict()})
    assert state["opt"]["param_groups"][0]["fused"] is True and len(state["opt"]["state"]) == len(list(net.parameters()))
    _same(_run(torch.optim.Adam, grads[8:], state, fused=True), _run(LeanAdam, grads[8:], state, fused=True))


def test_a_process_that_trains_with_lean_adam_never_imports_dynamo():
    """Construction, zero_grad, the first and later steps, state_dict and load_state_dict stay off
    torch._dynamo (whose import is seconds once per process); the control, torch's own Adam,
    imports it, so the check can fail."""
    script = textwrap.dedent("""
        import sys
        import torch
        from pih.optim import LeanAdam
        cls = LeanAdam if sys.argv[1] == "lean" else torch.optim.Adam
        net = torch.nn.Sequential(torch.nn.Linear(8, 16), torch.nn.ReLU(), torch.nn.Linear(16, 2))
        opt = cls(net.parameters(), lr=1e-3, fused=True)
        x = torch.randn(32, 8)
        for _ in range(3):
            opt.zero_grad(set_to_none=True)
            net(x).pow(2).mean().backward()
            opt.step()
        opt.load_state_dict(opt.state_dict())
        print("torch._dynamo" in sys.modules)
    """)
    seen = {name: subprocess.run([sys.executable, "-c", script, name], capture_output=True, text=True, check=True)
            .stdout.split()[-1] for name in ("lean", "adam")}
    assert seen == {"lean": "False", "adam": "True"}


def _scaler(opt: torch.optim.Optimizer) -> None:
    opt.grad_scale, opt.found_inf = torch.tensor(1.0), torch.tensor(0.0)


def _tensor_lr(opt: torch.optim.Optimizer) -> None:
    for group in opt.param_groups:
        group["lr"] = torch.tensor(group["lr"])


@pytest.mark.parametrize("case", [
    {"fused": True, "amsgrad": True}, {"fused": True, "maximize": True}, {"fused": True, "decoupled_weight_decay": True},
    {"fused": False}, {"fused": False, "foreach": True}, {"fused": True, "dtype": torch.float64},
    {"fused": True, "prepare": _scaler}, {"fused": True, "prepare": _tensor_lr}],
    ids=["amsgrad", "maximize", "decoupled", "unfused", "foreach", "float64", "grad-scaler", "tensor-lr"])
def test_what_the_short_path_does_not_cover_is_adams_own_step(case, adam_steps):
    grads = _grads(_net(case.get("dtype", torch.float32)), 12, seed=2)
    lean = _run(LeanAdam, grads, **case)
    assert len(adam_steps) == 12
    _same(lean, _run(torch.optim.Adam, grads, **case))


def test_step_hooks_run_once_a_step_on_either_path():
    """torch wraps Adam's step with the hooks once any Adam exists; the fallback must not run them
    a second time (the first step, and every step of an unfused optimizer)."""
    torch.optim.Adam(_net().parameters())  # Adam.step is now wrapped
    for kw, steps in (({"fused": True}, 5), ({"fused": False}, 5)):
        net = _net()
        opt = LeanAdam(net.parameters(), **kw)
        pre, post = [], []
        opt.register_step_pre_hook(lambda *a: pre.append(1))
        opt.register_step_post_hook(lambda *a: post.append(1))
        for step in _grads(net, steps):
            for p, grad in zip(net.parameters(), step):
                p.grad = grad
            opt.step()
        assert len(pre) == len(post) == steps, kw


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

        losses = [float(opt.step(closure).detach()) for _ in range(3)]
        results.append((losses, [p.detach().clone() for p in net.parameters()]))
    assert results[0][0] == results[1][0] and len(set(results[0][0])) == 3  # evaluated at each step's weights
    assert all(torch.equal(a, b) for a, b in zip(results[0][1], results[1][1]))
