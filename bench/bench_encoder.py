"""ResNet18 feature extraction at 60x60 against the machine's dense matmul rate."""

from __future__ import annotations

import inspect
import time

import torch
from torch.utils.flop_counter import FlopCounterMode

from common import Figure
from pih.policies.resnet import resnet18


def matmul_gflops(n: int = 2048, repeats: int = 10) -> float:
    """Measured fp32 dense matmul rate on all threads, GFLOP/s (2 n^3 per product)."""
    a, b = torch.randn(n, n), torch.randn(n, n)
    torch.mm(a, b)
    best = 0.0
    for _ in range(repeats):
        start = time.perf_counter()
        torch.mm(a, b)
        best = max(best, 2 * n**3 / (time.perf_counter() - start) / 1e9)
    return best


def resnet18_flops(size: int = 60) -> int:
    """FLOPs (2 per multiply-accumulate) of one ResNet18 forward at size x size, without the fc."""
    model = resnet18()
    model.fc = torch.nn.Identity()
    counter = FlopCounterMode(display=False)
    with counter, torch.inference_mode():
        model(torch.zeros(1, 3, size, size))
    return counter.get_total_flops()


def extraction_rate(fn, images: torch.Tensor, rounds: int = 5, repeats: int = 2) -> float:
    """Best images/s of ``fn`` over ``rounds`` rounds of ``repeats`` calls on ``images``."""
    with torch.inference_mode():
        fn(images)
        best = 0.0
        for _ in range(rounds):
            start = time.perf_counter()
            for _ in range(repeats):
                fn(images)
            best = max(best, repeats * len(images) / (time.perf_counter() - start))
    return best


def run() -> list[Figure]:
    from pih.data.features import compute_image_features
    from pih.policies.encoders import inference_encoder, random_encoder  # what the study uses

    batch = inspect.signature(compute_image_features).parameters["batch_size"].default
    encoder = random_encoder(0).eval()
    fast, path = inference_encoder(encoder)
    images = torch.randint(0, 256, (batch, 60, 60, 3), dtype=torch.uint8)
    eager = extraction_rate(encoder, images)
    best = extraction_rate(fast, images)
    gflops = matmul_gflops()
    flops = resnet18_flops()
    ideal = gflops * 1e9 / flops
    fraction = best / ideal
    return [
        Figure("dense matmul fp32, all threads", gflops, "GFLOP/s"),
        Figure("ResNet18 60x60 forward", flops / 1e9, "GFLOP/image"),
        Figure(f"feature extraction, eager PyTorch, batch {batch}", eager, "images/s",
               note=f"fraction of ideal {eager / ideal:.2f}"),
        Figure(f"feature extraction, pih's path ({path}), batch {batch}", best, "images/s",
               note=f"FLOP-limited ideal {ideal:.0f} images/s; {best / eager:.2f}x eager"),
        Figure("feature extraction, fraction of ideal", fraction, "fraction", ">= 0.6", fraction >= 0.6),
    ]
