"""Training speed: samples/s on cached image features, and images/s fine-tuning end to end.

- A real run (``pih.train.train``) on a small collected file (``REAL_DEMOS`` expert demos,
  ``random`` encoder, ``REAL_EPOCHS`` epochs) gives samples/s of its epochs (train epoch and valid
  pass, the run's own ``train_seconds``: its per-epoch checkpoint writes are not in it) and the
  recorded steps per demonstration.
- The same loop (``pih.train.train_epoch`` + ``pih.train.evaluate`` on splits normalised once,
  :func:`pih.train.with_net_inputs`, with the run's optimizer, :func:`pih.train.make_optimizer`) on synthetic tensors the size
  of the paper's 1000-demo file (features (N, 512), F/T, tip, actions; demos of the measured
  length, split 60/20/20) times one controller at full size: seconds per epoch, and
  the paper preset's epochs (the most; early stopping ends sooner) epochs against the 60 s target. Both
  K = 1 and K = 3 (with an EEf rollout) are timed. Per-epoch checkpoint writes are in neither figure.
- Fine-tuning: the whole :class:`~pih.policies.controllers.PolicyModule` (ResNet18 included)
  trained on uint8 images, batch ``FINETUNE_BATCH``, a few Adam steps after a warm-up.
"""

from __future__ import annotations

import os
import tempfile
import time
from pathlib import Path

import torch

from common import Figure, load_average, temporary_cache, tiny_dataset

CONTROLLER = "resnet+ee+ft-feat"
REAL_DEMOS = 20
REAL_EPOCHS = 5
PAPER_DEMOS = 1000
SYNTH_EPOCHS = 3
from pih.study.presets import PRESETS  # noqa: E402
from pih.threads import torch_threads  # noqa: E402

MAX_EPOCHS = PRESETS["paper"].epochs
"""Epochs of a paper-preset training run (the most; early stopping ends sooner)."""
TARGET_SECONDS = 60.0
FINETUNE_BATCH = 64
BATCH = PRESETS["paper"].batch_size
"""Samples per optimizer step in the study's trainings."""
FINETUNE_STEPS = 3


def real_run(root: Path) -> tuple[float, float, dict]:
    """Train samples/s of a real run, steps per demo, and the run's summary."""
    from pih.io import read_json
    from pih.train import SUMMARY_FILE, TrainConfig, train

    demos = tiny_dataset(root, REAL_DEMOS)
    cfg = TrainConfig(data=demos, controller=CONTROLLER, out=root / "run", encoder_weights="random",
                      epochs=REAL_EPOCHS, patience=REAL_EPOCHS)
    train(cfg, progress=False)  # includes the feature pass
    summary = read_json(root / "run" / SUMMARY_FILE)
    samples = summary["samples"]
    rate = samples["train"] * summary["epochs_run"] / summary["train_seconds"]
    return rate, sum(samples.values()) / REAL_DEMOS, summary


def synthetic_split(demos: int, steps: int, horizon: int, seed: int):
    """A :class:`pih.train.SplitTensors` of ``demos`` demos of ``steps`` steps, random but sized like the real one."""
    from pih.policies.losses import windows
    from pih.train import SplitTensors

    g = torch.Generator().manual_seed(seed)
    n = demos * steps
    index, mask = windows(torch.full((demos,), steps), horizon)
    return SplitTensors(x=torch.randn(n, 512, generator=g).relu(), ft=torch.randn(n, 6, generator=g),
                        ee=0.01 * torch.randn(n, 3, generator=g), actions=0.001 * torch.randn(n, 3, generator=g),
                        index=index, mask=mask)


def synthetic_epoch_seconds(steps_per_demo: int, horizon: int) -> tuple[float, int]:
    """Seconds per epoch (train + valid) of one controller on a 1000-demo-sized file, and its train samples."""
    from pih.data.splits import split_sizes
    from pih.policies.controllers import build_net, get_controller
    from pih.train import TrainConfig, as_rollout_model, evaluate, make_optimizer, train_epoch, with_net_inputs

    n_train, n_valid, _ = split_sizes(PAPER_DEMOS)
    train_split = synthetic_split(n_train, steps_per_demo, horizon, 0)
    valid_split = synthetic_split(n_valid, steps_per_demo, horizon, 1)
    net = build_net(get_controller(CONTROLLER), seed=0)
    net.fit_normalizers({"image": train_split.x, "ft": train_split.ft, "ee": train_split.ee, "action": train_split.actions})
    eef = None
    if horizon > 1:
        from pih.policies.losses import freeze

        eef_net = build_net(get_controller("eef"), seed=0)
        eef_net.fit_normalizers({"ee": train_split.ee, "action": train_split.actions})
        eef = as_rollout_model(freeze(eef_net))
    cfg = TrainConfig(data=Path("synthetic"), controller=CONTROLLER, out=Path("unused"), horizon=horizon)
    train_split, valid_split = with_net_inputs(train_split, net), with_net_inputs(valid_split, net)
    optimizer = make_optimizer(net, cfg, torch.device("cpu"))
    generator = torch.Generator().manual_seed(0)
    train_epoch(net, optimizer, train_split, cfg, eef, generator)  # warm-up
    start = time.perf_counter()
    for _ in range(SYNTH_EPOCHS):
        train_epoch(net, optimizer, train_split, cfg, eef, generator)
        evaluate(net, valid_split, horizon, eef)
    return (time.perf_counter() - start) / SYNTH_EPOCHS, len(train_split)


def finetune_images_per_second() -> float:
    """Images/s of end-to-end training (ResNet18 + head, Adam, fp32, CPU)."""
    from pih.policies.controllers import PolicyModule, build_net, get_controller
    from pih.policies.encoders import random_encoder
    from pih.train import TrainConfig, train_epoch

    spec = get_controller(CONTROLLER)
    n = FINETUNE_BATCH * (FINETUNE_STEPS + 1)
    split = synthetic_split(n, 1, 1, 2)
    split.x = torch.randint(0, 256, (n, 60, 60, 3), dtype=torch.uint8)
    net = build_net(spec, seed=0)
    net.fit_normalizers({"image": torch.randn(n, 512).relu(), "ft": split.ft, "ee": split.ee, "action": split.actions})
    model = PolicyModule(spec, random_encoder(0), net).train()
    for p in model.parameters():
        p.requires_grad_(True)
    cfg = TrainConfig(data=Path("synthetic"), controller=CONTROLLER, out=Path("unused"), batch_size=FINETUNE_BATCH,
                      finetune=True)
    optimizer = torch.optim.Adam(model.parameters(), lr=1e-4)
    generator = torch.Generator().manual_seed(0)
    warm = synthetic_split(FINETUNE_BATCH, 1, 1, 3)
    warm.x = split.x[:FINETUNE_BATCH]
    train_epoch(model, optimizer, warm, cfg, None, generator)
    timed = synthetic_split(n - FINETUNE_BATCH, 1, 1, 4)
    timed.x = split.x[FINETUNE_BATCH:]
    start = time.perf_counter()
    train_epoch(model, optimizer, timed, cfg, None, generator)
    return len(timed) / (time.perf_counter() - start)


def run() -> list[Figure]:
    with torch_threads(1):
        return cached_figures() + finetune_figures()


def cached_figures() -> list[Figure]:
    """On one torch thread, as ``pih train`` runs the frozen-encoder case (and the study, one task per core)."""
    with temporary_cache(), tempfile.TemporaryDirectory(prefix="pih-bench-train-") as tmp:
        real_rate, steps_per_demo, summary = real_run(Path(tmp))
    figures = [Figure("training, real run on cached features", real_rate, "train samples/s",
                      note=f"{CONTROLLER}, {REAL_DEMOS} demos ({summary['samples']['train']} train samples), "
                           f"{summary['epochs_run']} epochs incl. valid pass, not the checkpoint writes, "
                           f"1 torch thread")]
    steps = max(1, round(steps_per_demo))
    rate = matmul_flops_per_second()
    for horizon in (1, 3):
        seconds, n_train = synthetic_epoch_seconds(steps, horizon)
        total = seconds * MAX_EPOCHS
        bound = epoch_flops(n_train, horizon) / rate
        figures += [
            Figure(f"training K={horizon}, {PAPER_DEMOS}-demo size, cached features", n_train / seconds,
                   "train samples/s", note=f"{n_train} train samples ({steps} steps/demo measured), epoch incl. valid pass"),
            Figure(f"one controller K={horizon}, {MAX_EPOCHS} epochs at {PAPER_DEMOS}-demo size", total, "s",
                   f"<= {TARGET_SECONDS:.0f}", total <= TARGET_SECONDS,
                   f"{seconds:.2f} s/epoch x {MAX_EPOCHS} (the most; early stopping ends sooner); synthetic "
                   f"features, 1 torch thread"),
            Figure(f"one controller K={horizon}, ratio to its FLOP bound", seconds / bound, "x",
                   note=f"FLOP bound {bound * MAX_EPOCHS:.1f} s for {MAX_EPOCHS} epochs: the epoch's matmul FLOPs "
                        f"(forward, weight gradients, the input gradients the step computes, the EEf rollout, the "
                        f"valid pass) at this core's fp32 rate for the head's own shape, {rate / 1e9:.0f} GFLOP/s"),
        ]
    return figures


def matmul_flops_per_second(repeats: int = 50) -> float:
    """fp32 FLOP/s of one thread on the widest layer's matmul (batch x 572 @ 572 x 256)."""
    from pih.policies.controllers import HEAD_HIDDEN

    a, b = torch.randn(BATCH, 572), torch.randn(572, HEAD_HIDDEN)
    for _ in range(5):
        a @ b
    start = time.perf_counter()
    for _ in range(repeats):
        a @ b
    return 2 * BATCH * 572 * HEAD_HIDDEN * repeats / (time.perf_counter() - start)


def epoch_flops(n_train: int, horizon: int) -> float:
    """Matmul FLOPs of one epoch of :data:`CONTROLLER` (train + valid pass) at ``horizon``: per train
    sample the forward (2 per weight), the weight gradient (2 per weight) and the input gradient of
    every layer whose input needs one (2 per weight; not the first layer of the feature MLP, whose
    input is data, and in the head's first layer only the feature MLP's columns: the frozen image
    features get none, :mod:`pih.policies.concat_linear`), plus K - 1 EEf forwards and input
    gradients; per valid sample one forward (:func:`pih.train.evaluate_windows`: the K-step and
    the 1-step loss share it) and K - 1 EEf forwards."""
    from pih.data.splits import split_sizes
    from pih.policies.controllers import build_net, get_controller

    def weights(net: torch.nn.Module) -> list[int]:
        return [m.in_features * m.out_features for m in net.modules() if isinstance(m, torch.nn.Linear)]

    net, eef = build_net(get_controller(CONTROLLER), seed=0), build_net(get_controller("eef"), seed=0)
    w, w_eef = weights(net), weights(eef)
    first_feature_layer = net.feature_mlp[0].in_features * net.feature_mlp[0].out_features if net.feature_mlp else 0
    trained_columns = net.feature_mlp[-2].out_features if net.feature_mlp else 0
    frozen_head_inputs = net.head[0].out_features * (net.head[0].in_features - trained_columns)
    input_gradient = sum(w) - first_feature_layer - frozen_head_inputs
    train = 2 * sum(w) * 2 + 2 * input_gradient + (horizon - 1) * 2 * sum(w_eef) * 2
    _, n_valid_demos, _ = split_sizes(PAPER_DEMOS)
    n_valid = n_train * n_valid_demos // split_sizes(PAPER_DEMOS)[0]
    valid = 2 * sum(w) + (horizon - 1) * 2 * sum(w_eef)
    return n_train * train + n_valid * valid


def finetune_figures() -> list[Figure]:
    figures = []
    for threads in sorted({1, os.cpu_count() or 1}):
        with torch_threads(threads):
            rate = finetune_images_per_second()
        figures.append(Figure(f"fine-tuning end to end (ResNet18 + head), CPU fp32, {threads} torch thread(s)", rate,
                              "images/s", note=f"batch {FINETUNE_BATCH}, {FINETUNE_STEPS} Adam steps after 1 warm-up; "
                                               f"load average {load_average():.1f}"))
    return figures
