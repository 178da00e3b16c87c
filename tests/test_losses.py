"""The multi-step-ahead loss (paper eq. 2) against a direct per-sample loop, and its windows."""

from __future__ import annotations

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from pih.errors import PihError
from pih.policies.controllers import build_net
from pih.policies.losses import LOSS_SCALE, freeze, multi_step_loss, rollout, windows
from pih.policies.registry import get_controller


def _eef() -> torch.nn.Module:
    net = build_net(get_controller("eef"), seed=3)
    net.fit_normalizers({"ee": 0.4 + 0.01 * torch.randn(100, 3), "action": 0.001 * torch.randn(100, 3)})
    return freeze(net)


def _loop_loss(first, ee, actions, lengths, horizon, eef) -> torch.Tensor:
    """Eq. 2 written out one sample at a time over episodes stored back to back."""
    losses, offset = [], 0
    for length in lengths:
        for s in range(length):
            i = offset + s
            delta, position, errors = first[i], ee[i], []
            for k in range(horizon):
                if s + k >= length:
                    break
                if k > 0:
                    position = position + delta
                    delta = eef(position[None])[0]
                errors.append((((delta - actions[i + k]) * LOSS_SCALE) ** 2).sum())
            losses.append(torch.stack(errors).mean())
        offset += length
    return torch.stack(losses).mean()


@pytest.mark.parametrize("horizon", [1, 2, 3])
def test_batched_loss_equals_the_per_sample_loop(horizon: int) -> None:
    g = torch.Generator().manual_seed(horizon)
    lengths = [5, 1, 2, 7]
    n = sum(lengths)
    first = 0.002 * torch.randn(n, 3, generator=g, dtype=torch.float64)
    ee = 0.4 + 0.01 * torch.randn(n, 3, generator=g, dtype=torch.float64)
    actions = 0.002 * torch.randn(n, 3, generator=g, dtype=torch.float64)
    net = _eef().double()
    eef = lambda e: net(None, None, e)  # noqa: E731
    index, mask = windows(torch.tensor(lengths), horizon)
    batched = multi_step_loss(first, ee, actions[index], mask, eef if horizon > 1 else None)
    torch.testing.assert_close(batched, _loop_loss(first, ee, actions, lengths, horizon, eef), rtol=1e-12, atol=0)


def test_eq2_worked_by_hand_on_two_samples_through_the_training_loss() -> None:
    """The paper's eq. 2 as pih trains it, on numbers worked out by hand: the controller's action from
    o_t against a_t, then EEf steps from the *predicted* tip (ee_t + the actions so far, never the
    measured ee_{t+k}) against the demo's next actions, squared norms in mm^2 averaged over the
    valid steps (1/K, not summed), then over the samples. EEf(p) = -p / 2; episodes of 3 and 2 steps.
    Row 0: ee 0, d (1, -1/2, -1/4) mm along x, a = 0: (1 + 1/4 + 1/16) / 3 = 0.4375.
    Row 3: ee (0, 2, 0) mm, d0 = 0 against a (0, 0, 1), EEf(0, 2, 0) = (0, -1, 0) = a_4, step 2
    past the end: (1 + 0) / 2 = 0.5."""
    import pih.train as train_mod

    mm = 1e-3
    far = [100, 100, 100]  # measured tips the rollout must not read
    ee = torch.tensor([[0, 0, 0], far, far, [0, 2, 0], far], dtype=torch.float64) * mm
    actions = torch.tensor([[0, 0, 0], [0, 0, 0], [0, 0, 0], [0, 0, 1], [0, -1, 0]], dtype=torch.float64) * mm
    split = train_mod.SplitTensors(None, None, ee, actions, *windows(torch.tensor([3, 2]), 3))
    first = torch.tensor([[1, 0, 0], [0, 0, 0]], dtype=torch.float64) * mm

    def controller(x, ft, tip):
        return first

    rows = torch.tensor([0, 3])
    losses = train_mod.batch_loss(controller, split, rows, 3, lambda p: -0.5 * p)
    torch.testing.assert_close(losses, torch.tensor([0.4375, 0.5], dtype=torch.float64), rtol=1e-12, atol=1e-12)
    assert float(losses.mean()) == pytest.approx(0.46875, rel=1e-12)
    one_step = train_mod.batch_loss(controller, split, rows, 1, None)  # eq. 1: the first action alone
    torch.testing.assert_close(one_step, torch.tensor([1.0, 1.0], dtype=torch.float64), rtol=1e-12, atol=1e-12)


def test_k1_is_the_plain_mse_in_mm2() -> None:
    first, target = torch.randn(10, 3) * 1e-3, torch.randn(10, 3) * 1e-3
    index, mask = windows(torch.tensor([10]), 1)
    loss = multi_step_loss(first, torch.zeros(10, 3), target[index], mask, None)
    torch.testing.assert_close(loss, ((first - target) * 1e3).pow(2).sum(1).mean())


def test_one_step_per_sample_loss_is_the_masked_mean_bit_for_bit() -> None:
    """K = 1 skips the mask's arithmetic; the losses and their gradients are those of the masked
    mean over the window, bit for bit (a run's weights must not depend on the shortcut)."""
    from pih.policies.losses import per_sample_loss

    g = torch.Generator().manual_seed(0)
    predicted = (2e-3 * torch.randn(257, 1, 3, generator=g)).requires_grad_()
    target = 2e-3 * torch.randn(257, 1, 3, generator=g)
    mask = torch.ones(257, 1, dtype=torch.bool)
    got = per_sample_loss(predicted, target, mask)
    (got_grad,) = torch.autograd.grad(got.mean(), predicted)
    err = ((predicted - target) * LOSS_SCALE).pow(2).sum(-1)
    m = mask.to(err.dtype)
    want = (err * m).sum(-1) / m.sum(-1).clamp_min(1.0)
    (want_grad,) = torch.autograd.grad(want.mean(), predicted)
    assert got.shape == (257,)
    assert torch.equal(got, want) and torch.equal(got_grad, want_grad)


def test_windows_mask_steps_past_the_episode_end() -> None:
    index, mask = windows(torch.tensor([3, 1, 2]), 3)
    assert mask.tolist() == [[True, True, True], [True, True, False], [True, False, False],
                             [True, False, False], [True, True, False], [True, False, False]]
    assert index[mask].tolist() == [0, 1, 2, 1, 2, 2, 3, 4, 5, 5]


@settings(max_examples=40, deadline=None, derandomize=True, database=None)
@given(st.lists(st.integers(1, 9), min_size=1, max_size=6), st.integers(1, 12))
def test_windows_never_cross_an_episode_boundary(lengths: list[int], horizon: int) -> None:
    """Any episode lengths, any K: sample i at step s of an episode of T steps targets i + k exactly
    when s + k < T, and every masked entry points at i itself (never into the next episode)."""
    index, mask = windows(torch.tensor(lengths), horizon)
    steps = [s for length in lengths for s in range(length)]
    remaining = [length - s for length in lengths for s in range(length)]
    assert index.shape == mask.shape == (len(steps), horizon)
    for i, left in enumerate(remaining):
        assert mask[i].tolist() == [k < left for k in range(horizon)]
        assert index[i].tolist() == [i + k if k < left else i for k in range(horizon)]


def test_gradients_reach_the_controller_through_the_frozen_eef() -> None:
    net = _eef()
    first = (0.001 * torch.randn(4, 3)).requires_grad_(True)
    ee = 0.4 + 0.01 * torch.randn(4, 3)
    # the target of step 0 equals the prediction: any gradient comes through the EEf rollout
    target = torch.stack([first.detach(), torch.zeros(4, 3), torch.zeros(4, 3)], dim=1)
    loss = multi_step_loss(first, ee, target, torch.ones(4, 3, dtype=torch.bool), lambda e: net(None, None, e))
    loss.backward()
    assert first.grad is not None and first.grad.abs().sum() > 0
    assert all(p.grad is None and not p.requires_grad for p in net.parameters())


def test_masked_steps_get_no_gradient_and_no_loss() -> None:
    net = _eef()
    first = (0.001 * torch.randn(2, 3)).requires_grad_(True)
    target = torch.stack([first.detach(), torch.full((2, 3), 5.0)], dim=1)  # huge target, masked
    mask = torch.tensor([[True, False], [True, False]])
    loss = multi_step_loss(first, torch.zeros(2, 3), target, mask, lambda e: net(None, None, e))
    loss.backward()
    assert float(loss.detach()) == 0.0 and float(first.grad.abs().sum()) == 0.0


def test_horizon_above_one_without_eef_is_a_clear_error() -> None:
    with pytest.raises(PihError, match="needs the EEf model"):
        rollout(torch.zeros(2, 3), torch.zeros(2, 3), 2, None)
