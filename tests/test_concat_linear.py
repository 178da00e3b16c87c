"""The head's first layer over concatenated inputs: autograd's numbers, without the unused input gradient."""

from __future__ import annotations

import pytest
import torch

from pih.policies import controllers
from pih.policies.concat_linear import concat_linear

BIT_EQUAL = torch.backends.cpu.get_cpu_capability() == "AVX512"
"""Where the README's "same weights as before" rests: MKL's AVX-512 kernels sum a slice of the
weight in the same order as the whole (hidden 256); elsewhere the input gradient may differ from
autograd's in the last bit."""


def _plain(parts, layer):
    return layer(torch.cat(parts, dim=-1))


def _same(want: torch.Tensor, got: torch.Tensor) -> None:
    if BIT_EQUAL:
        assert torch.equal(want, got)
    else:
        torch.testing.assert_close(got, want, rtol=1e-5, atol=1e-6)


def _run(fn, layer: torch.nn.Linear, parts: list[torch.Tensor]) -> tuple[torch.Tensor, ...]:
    layer.zero_grad(set_to_none=True)
    leaves = [p.detach().clone().requires_grad_(p.requires_grad) for p in parts]
    out = fn(leaves, layer)
    (out.relu() * torch.linspace(-1.0, 1.0, out.shape[-1])).sum().backward()
    return (out.detach(), layer.weight.grad.clone(), layer.bias.grad.clone(),
            *[p.grad for p in leaves if p.requires_grad])


@pytest.mark.parametrize("rows", [1, 37, 256])
@pytest.mark.parametrize("widths, needs", [((512, 60), (False, True)), ((512, 3, 60), (False, False, True)),
                                           ((512, 6, 60), (False, True, True))])
def test_output_and_gradients_equal_autograds(rows: int, widths: tuple[int, ...], needs: tuple[bool, ...]) -> None:
    torch.manual_seed(0)
    layer = torch.nn.Linear(sum(widths), 256)
    parts = [torch.randn(rows, w).requires_grad_(n) for w, n in zip(widths, needs)]
    want, got = _run(_plain, layer, parts), _run(concat_linear, layer, parts)
    assert len(want) == len(got)
    assert torch.equal(want[0], got[0]) and torch.equal(want[1], got[1]) and torch.equal(want[2], got[2])
    for w, g in zip(want[3:], got[3:]):
        _same(w, g)


def test_the_frozen_columns_input_gradient_is_never_computed(monkeypatch: pytest.MonkeyPatch) -> None:
    shapes: list[tuple[int, ...]] = []
    mm = torch.Tensor.mm

    def recording_mm(self: torch.Tensor, other: torch.Tensor) -> torch.Tensor:
        out = mm(self, other)
        shapes.append(tuple(out.shape))
        return out

    layer = torch.nn.Linear(572, 256)
    frozen, trained = torch.randn(37, 512), torch.randn(37, 60, requires_grad=True)
    out = concat_linear([frozen, trained], layer)
    monkeypatch.setattr(torch.Tensor, "mm", recording_mm)  # the custom backward's products
    out.sum().backward()
    monkeypatch.undo()
    # the weight's gradient (256, 572) and the trained part's (37, 60); never the whole input's (37, 572)
    assert sorted(shapes) == [(37, 60), (256, 572)]
    assert trained.grad is not None and trained.grad.shape == (37, 60)


def test_the_custom_backward_is_taken_only_where_it_saves_work() -> None:
    layer = torch.nn.Linear(572, 256)
    name = lambda out: type(out.grad_fn).__name__ if out.grad_fn is not None else None  # noqa: E731
    frozen, trained = torch.randn(4, 512), torch.randn(4, 60, requires_grad=True)
    assert name(concat_linear([frozen, trained], layer)) == "_ConcatLinearBackward"
    # fine-tuning: every part trained, or the image trained beside a frozen raw input (3 of 515 columns)
    assert name(concat_linear([frozen.clone().requires_grad_(True), trained], layer)) == "AddmmBackward0"
    raw = torch.nn.Linear(515, 256)
    assert name(concat_linear([frozen.clone().requires_grad_(True), torch.randn(4, 3)], raw)) == "AddmmBackward0"
    assert name(concat_linear([torch.randn(4, 512), torch.randn(4, 60)], layer)) == "AddmmBackward0"
    with torch.autocast("cpu", dtype=torch.bfloat16):
        assert name(concat_linear([frozen, trained], layer)) == "AddmmBackward0"
    with torch.no_grad():
        assert concat_linear([frozen, trained], layer).grad_fn is None


def test_its_gradient_cannot_be_differentiated_again() -> None:
    layer = torch.nn.Linear(572, 256)
    trained = torch.randn(4, 60, requires_grad=True)
    out = concat_linear([torch.randn(4, 512), trained], layer).pow(2).sum()
    (grad,) = torch.autograd.grad(out, trained, create_graph=True)
    with pytest.raises(RuntimeError):
        grad.sum().backward()


@pytest.mark.filterwarnings("ignore::FutureWarning")  # torch.jit is deprecated; pih still traces
def test_a_traced_feature_controller_runs_the_plain_layer() -> None:
    net = controllers.build_net(controllers.get_controller("resnet+ft-feat"), seed=0)
    args = (torch.randn(3, 512), torch.randn(3, 6), torch.randn(3, 3))
    traced = torch.jit.trace(net, args)  # in grad mode: the trace's check re-runs it under no_grad
    assert torch.equal(traced(*args), net(*args))


def test_a_feature_controllers_training_step_is_unchanged(monkeypatch: pytest.MonkeyPatch) -> None:
    """A ``-feat`` controller's parameter gradients equal those of plain ``linear(cat(...))``."""
    spec = controllers.get_controller("resnet+ee+ft-feat")
    data = {"image": torch.randn(300, 512), "ft": torch.randn(300, 6), "ee": torch.randn(300, 3) * 0.01,
            "action": torch.randn(300, 3) * 1e-3}

    def grads() -> dict[str, torch.Tensor]:
        net = controllers.build_net(spec, seed=3)
        net.fit_normalizers(data)
        out = net(data["image"][:256], data["ft"][:256], data["ee"][:256])
        ((out - data["action"][:256]) * 1000).pow(2).sum(-1).mean().backward()
        return {k: p.grad for k, p in net.named_parameters()}

    new = grads()
    monkeypatch.setattr(controllers, "concat_linear", _plain)
    old = grads()
    assert new.keys() == old.keys()
    for k in new:
        _same(old[k], new[k])
