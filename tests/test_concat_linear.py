"""The head's first layer over concatenated inputs: autograd's numbers, without the unused input gradient."""

from __future__ import annotations

import pytest
import torch

from pih.policies import controllers
from pih.policies.concat_linear import concat_linear


def _plain(parts, layer):
    return layer(torch.cat(parts, dim=-1))


def _run(fn, layer: torch.nn.Linear, parts: list[torch.Tensor]) -> tuple[torch.Tensor, ...]:
    layer.zero_grad(set_to_none=True)
    leaves = [p.detach().clone().requires_grad_(p.requires_grad) for p in parts]
    out = fn(leaves, layer)
    (out.relu() * torch.linspace(-1.0, 1.0, out.shape[-1])).sum().backward()
    return (out.detach(), layer.weight.grad.clone(), layer.bias.grad.clone(),
            *[p.grad for p in leaves])


@pytest.mark.parametrize("rows", [1, 37, 256])
@pytest.mark.parametrize("widths, needs", [((512, 60), (False, True)), ((512, 3, 60), (False, False, True)),
                                           ((512, 6, 60), (False, True, True))])
def test_output_and_gradients_equal_autograd_bit_for_bit(rows: int, widths: tuple[int, ...],
                                                          needs: tuple[bool, ...]) -> None:
    torch.manual_seed(0)
    layer = torch.nn.Linear(sum(widths), 256)
    parts = [torch.randn(rows, w).requires_grad_(n) for w, n in zip(widths, needs)]
    want = _run(_plain, layer, parts)
    got = _run(concat_linear, layer, parts)
    for w, g in zip(want, got):
        assert (w is None) == (g is None)
        if w is not None:
            assert torch.equal(w, g)
    # parts that need no gradient get none: the image features are frozen
    assert [g is not None for g in got[3:]] == list(needs)


def test_the_custom_backward_is_taken_only_where_it_saves_work() -> None:
    layer = torch.nn.Linear(572, 256)
    frozen, trained = torch.randn(4, 512), torch.randn(4, 60, requires_grad=True)
    assert type(concat_linear([frozen, trained], layer).grad_fn).__name__ == "_ConcatLinearBackward"
    # fine-tuning (every part trained), no part trained, or no autograd: plain linear of the concatenation
    assert type(concat_linear([frozen.requires_grad_(True), trained], layer).grad_fn).__name__ == "AddmmBackward0"
    assert type(concat_linear([torch.randn(4, 512), torch.randn(4, 60)], layer).grad_fn).__name__ == "AddmmBackward0"
    with torch.no_grad():
        assert concat_linear([torch.randn(4, 512), trained], layer).grad_fn is None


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
    assert new.keys() == old.keys() and all(torch.equal(new[k], old[k]) for k in new)
