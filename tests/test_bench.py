"""The FLOP bounds ``make bench`` divides its timings by (bench/), held to independent counts of the code they bound.

Nothing here is timed: a bound that counts work the code does not do makes every ratio beside it too small.
"""

from __future__ import annotations

import importlib
from pathlib import Path
from types import ModuleType

import pytest
import torch
from torch.utils.flop_counter import FlopCounterMode

BENCH = Path(__file__).resolve().parents[1] / "bench"


def _bench(name: str, monkeypatch: pytest.MonkeyPatch) -> ModuleType:
    monkeypatch.syspath_prepend(str(BENCH))
    return importlib.import_module(name)


def test_resnet18_bound_is_the_policys_encoder_forward(monkeypatch: pytest.MonkeyPatch) -> None:
    """The encoder and policy bounds' FLOPs are the ResNet18 trunk the controllers run at 60x60:
    2 per multiply-accumulate of every convolution, from each layer's own output shape."""
    from pih.policies.encoders import random_encoder

    encoder = random_encoder(0).eval()
    macs: list[int] = []

    def count(module: torch.nn.Module, _inputs: tuple, out: torch.Tensor) -> None:
        if isinstance(module, torch.nn.Conv2d):
            kh, kw = module.kernel_size
            macs.append(out.numel() * module.in_channels // module.groups * kh * kw)
        elif isinstance(module, torch.nn.Linear):
            macs.append(out.numel() * module.in_features)

    hooks = [m.register_forward_hook(count) for m in encoder.modules()]
    with torch.inference_mode():
        encoder(torch.zeros(1, 60, 60, 3, dtype=torch.uint8))
    for h in hooks:
        h.remove()
    assert len(macs) == 20  # the stem, 16 convolutions in the blocks, 3 downsamples; no fc
    assert _bench("bench_encoder", monkeypatch).resnet18_flops() == 2 * sum(macs)


@pytest.mark.parametrize("horizon", [1, 3])
def test_training_bound_counts_the_matmuls_the_epoch_computes(horizon: int, monkeypatch: pytest.MonkeyPatch) -> None:
    """``one controller K=..., ratio to its FLOP bound``: the bound's FLOPs are those torch's
    counter sees in pih.train's own train epoch and validation pass on normalised splits (no
    input gradient for the frozen image columns, one validation forward for both losses)."""
    from pih.data.splits import split_sizes
    from pih.policies.controllers import build_net, get_controller
    from pih.policies.losses import freeze
    from pih.train import TrainConfig, as_rollout_model, evaluate, make_optimizer, train_epoch, with_net_inputs

    bench = _bench("bench_train", monkeypatch)
    train_split, valid_split = bench.synthetic_split(10, 30, horizon, 0), bench.synthetic_split(4, 30, horizon, 1)
    net = build_net(get_controller(bench.CONTROLLER), seed=0)
    net.fit_normalizers({"image": train_split.x, "ft": train_split.ft, "ee": train_split.ee,
                         "action": train_split.actions})
    eef = None
    if horizon > 1:
        eef_net = build_net(get_controller("eef"), seed=0)
        eef_net.fit_normalizers({"ee": train_split.ee, "action": train_split.actions})
        eef = as_rollout_model(freeze(eef_net))
    cfg = TrainConfig(data=Path("synthetic"), controller=bench.CONTROLLER, out=Path("unused"), horizon=horizon)
    train_split, valid_split = with_net_inputs(train_split, net), with_net_inputs(valid_split, net)
    optimizer = make_optimizer(net, cfg, torch.device("cpu"))
    counted = []
    for step in (lambda: train_epoch(net, optimizer, train_split, cfg, eef, torch.Generator().manual_seed(0)),
                 lambda: evaluate(net, valid_split, horizon, eef)):
        counter = FlopCounterMode(display=False)
        with counter:
            step()
        counted.append(counter.get_total_flops())
    n_train = 18000
    n_valid = n_train * split_sizes(bench.PAPER_DEMOS)[1] // split_sizes(bench.PAPER_DEMOS)[0]
    want = n_train * counted[0] / len(train_split) + n_valid * counted[1] / len(valid_split)
    assert bench.epoch_flops(n_train, horizon) == pytest.approx(want, rel=1e-12)
