"""Policy latency, batch 1, the full path from a raw observation dict to the action.

A real checkpoint (``resnet+ee+ft-feat``, the widest controller: ResNet18 plus the F/T and tip
feature MLP; 5 expert demos, one epoch, ``random`` encoder weights: latency does not depend on
the weights) is timed on its recorded observations, >= 1000 calls per path after a warm-up:

- eager PyTorch: ``Policy.select_action`` (``torch.inference_mode``, weights in ``channels_last``
  as ``Policy.load`` leaves them), on one torch thread and on every core;
- traced + frozen with ``torch.jit`` (conv/batch-norm folding, ``optimize_for_inference``: the
  path that wins for batched feature extraction, slower at batch 1);
- ONNX Runtime: ``pih.export.OnnxPolicy.select_action`` on the file ``pih export`` writes, graph
  optimisation ``all``, on one intra-op thread and on every core (``OnnxPolicy``'s default, the
  deployment path whose figures are checked against the targets);
- ONNX Runtime on the int8 export (``pih export --precision int8``: static QDQ quantisation
  calibrated on the training split), on one thread and on every core: the reduced-precision
  path, checked against the fp32 file to :data:`pih.quantize.INT8_P99_TOLERANCE_MM` instead of
  1e-5 m, with the second round's targets (p50 <= 1 ms and p99 <= 2 ms on all cores, p50 <= 2 ms
  on one thread);
- ``torch.compile`` (of the channels_last module) only with ``PIH_BENCH_COMPILE=1``: 15 s to
  minutes of compilation on 2 cores, and it was not faster than channels_last alone here.

Timing runs in rounds: each round times every path for a block of consecutive calls, so each
path runs warm (its weights in cache, as in a control loop that calls one policy) while a shared
machine's load drift hits all paths alike. Every path must give the eager actions to 1e-5 m
before it is timed. Besides the wall time (the figure), each call's CPU time
(``time.thread_time``, the calling thread only) is noted. The last figures are the FLOP bound,
ResNet18's forward at the one-thread dense matmul rate, and each ONNX Runtime path's p50 over it.
"""

from __future__ import annotations

import copy
import os
import tempfile
import time
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Mapping

import numpy as np
import torch

from common import Figure, load_average, percentiles_ms, temporary_cache, tiny_checkpoint, tiny_dataset

CONTROLLER = "resnet+ee+ft-feat"
CALLS = 1000
BLOCK = 100
"""Consecutive calls of one path per round (``CALLS / BLOCK`` rounds)."""
WARMUP = 50
TOLERANCE = 1e-5
P50_TARGET_MS, P99_TARGET_MS = 2.0, 5.0
INT8_TARGETS_MS = {"all": (1.0, 2.0), "one": (2.0, None)}
"""(p50, p99) targets of the int8 paths, ms (issue: a sub-millisecond policy)."""

EAGER = "eager PyTorch (Policy.select_action), 1 thread"
ORT_ONE = "ONNX Runtime, 1 thread"
ORT_ALL = "ONNX Runtime, all cores (OnnxPolicy default)"
INT8_ONE = "ONNX Runtime int8, 1 thread"
INT8_ALL = "ONNX Runtime int8, all cores"

Obs = Mapping[str, np.ndarray]
Act = Callable[[Obs], np.ndarray]


def recorded_rows(demos: Path) -> list[dict[str, np.ndarray]]:
    """Every recorded observation of the file as one dict per step."""
    import h5py

    with h5py.File(demos, "r") as f:
        groups = [f["data"][d]["obs"] for d in f["data"]]
        stacked = {k: np.concatenate([g[k][()] for g in groups]) for k in ("image", "ft", "ee")}
    return [{k: v[i] for k, v in stacked.items()} for i in range(len(stacked["ee"]))]


def _torch_path(policy, module: torch.nn.Module) -> Act:
    """``policy.select_action``'s path (same conversion of the dict) with another module."""
    from pih.policies.policy import _to_tensors

    shape = policy._image_shape()

    def act(obs: Obs) -> np.ndarray:
        image, ft, ee = _to_tensors({k: np.asarray(v)[None] for k, v in obs.items()}, policy.spec, shape)
        with torch.inference_mode():
            return module(image, ft, ee)[0].numpy()

    return act


def jit_frozen(policy, row: Obs) -> torch.nn.Module:
    from pih.policies.policy import _to_tensors

    example = _to_tensors({k: np.asarray(v)[None] for k, v in row.items()}, policy.spec, policy._image_shape())
    with torch.no_grad(), warnings.catch_warnings():
        warnings.simplefilter("ignore")  # torch.jit is deprecated in favour of torch.export
        traced = torch.jit.trace(copy.deepcopy(policy.module).eval(), example)
        return torch.jit.optimize_for_inference(torch.jit.freeze(traced))


def paths(policy, onnx_path: Path, rows: list, int8_path: Path | None = None) -> dict[str, tuple[int, Act]]:
    """Every timed path as ``name -> (torch threads, act)``."""
    from pih.export import OnnxPolicy, deployment_threads

    cores = deployment_threads()
    out = {
        EAGER: (1, policy.select_action),
        f"eager PyTorch, {cores} torch threads": (cores, policy.select_action),
        "PyTorch jit trace+freeze, 1 thread": (1, _torch_path(policy, jit_frozen(policy, rows[0]))),
        ORT_ONE: (1, OnnxPolicy(onnx_path, threads=1).select_action),
        ORT_ALL: (1, OnnxPolicy(onnx_path).select_action),
    }
    if int8_path is not None:
        out[INT8_ONE] = (1, OnnxPolicy(int8_path, threads=1).select_action)
        out[INT8_ALL] = (1, OnnxPolicy(int8_path).select_action)
    return out


def int8_error_figure(onnx_path: Path, int8_path: Path, demos: Path) -> Figure:
    """The int8 file's action error against the fp32 file on recorded observations, mm."""
    from pih.export import OnnxPolicy
    from pih.quantize import INT8_P99_TOLERANCE_MM, action_error, recorded_observations

    fp32, int8 = OnnxPolicy(onnx_path), OnnxPolicy(int8_path)
    error = action_error(fp32, int8, recorded_observations(demos, "test", fp32.keys, 512))
    return Figure("int8 action error p99 against fp32 (recorded test-split observations)", error.p99_mm, "mm",
                  f"<= {INT8_P99_TOLERANCE_MM}", error.p99_mm <= INT8_P99_TOLERANCE_MM,
                  f"max {error.max_mm:.3f} mm, mean {error.mean_mm:.4f} mm over {error.samples} observations; "
                  f"plan {int8.metadata.get('int8_plan')}, {int8.metadata.get('int8_weights')} weights")


def compiled_path(policy, rows: list) -> tuple[Act, float]:
    start = time.perf_counter()
    module = copy.deepcopy(policy.module).to(memory_format=torch.channels_last)  # compile alone gained ~7% here
    act = _torch_path(policy, torch.compile(module))
    act(rows[0])
    return act, time.perf_counter() - start


def check_same(paths: dict[str, Act], reference: Act, rows: list) -> None:
    want = np.stack([reference(r) for r in rows[:20]])
    for name, act in paths.items():
        diff = float(np.abs(np.stack([act(r) for r in rows[:20]]) - want).max())
        if not diff <= TOLERANCE:
            raise AssertionError(f"{name} differs from eager PyTorch by {diff:.3g} m")


@dataclass
class Timings:
    """Per-call durations, s: ``wall`` (what the control loop waits) and ``cpu`` (this thread's CPU
    time, close to the wall time on an idle core for one-thread paths)."""

    wall: list[float]
    cpu: list[float]


def time_in_rounds(paths: dict[str, tuple[int, Act]], rows: list, calls: int = CALLS,
                   block: int = BLOCK) -> dict[str, Timings]:
    """Wall and CPU seconds per call of every path: ``calls / block`` rounds, each timing every
    path for ``block`` consecutive calls (after ``WARMUP`` calls per path in the first round)."""
    from pih.threads import torch_threads

    times = {name: Timings([], []) for name in paths}
    wall, cpu = time.perf_counter, time.thread_time
    for r in range(calls // block):
        for name, (threads, act) in paths.items():
            with torch_threads(threads):
                if r == 0:
                    for i in range(WARMUP):
                        act(rows[i % len(rows)])
                for i in range(r * block, (r + 1) * block):
                    w, c = wall(), cpu()
                    act(rows[i % len(rows)])
                    times[name].cpu.append(cpu() - c)
                    times[name].wall.append(wall() - w)
    return times


def _targets(name: str) -> tuple[float | None, float | None]:
    if name == ORT_ALL:
        return P50_TARGET_MS, P99_TARGET_MS
    if name == INT8_ALL:
        return INT8_TARGETS_MS["all"]
    if name == INT8_ONE:
        return INT8_TARGETS_MS["one"]
    return None, None


def _latency_figures(name: str, t: Timings) -> list[Figure]:
    p, c = percentiles_ms(t.wall), percentiles_ms(t.cpu)
    note = f"{len(t.wall)} calls; CPU time p50 {c[50]:.2f} ms, p99 {c[99]:.2f} ms"
    checks = [(f"<= {bound}", p[q] <= bound) if bound is not None else ("", None)
              for q, bound in zip((50, 99), _targets(name))]
    return [Figure(f"latency p50, {name}", p[50], "ms", *checks[0], note),
            Figure(f"latency p99, {name}", p[99], "ms", *checks[1], note)]


def measure(run_dir: Path, onnx_path: Path, rows: list, int8_path: Path | None = None) -> list[Figure]:
    from pih.policies.policy import Policy

    policy = Policy.load(run_dir)
    load_before = load_average()
    timed = paths(policy, onnx_path, rows, int8_path)
    compile_seconds = None
    if os.environ.get("PIH_BENCH_COMPILE") == "1":
        act, compile_seconds = compiled_path(policy, rows)
        timed["torch.compile (inductor), channels_last, 1 thread"] = (1, act)
    check_same({name: act for name, (_, act) in timed.items() if "int8" not in name}, policy.select_action, rows)
    times = time_in_rounds(timed, rows)
    bound = flop_bound()
    figures = summarise(times, compile_seconds, (load_before, load_average()))
    return figures + [bound] + bound_ratios(times, bound.value)


def bound_ratios(times: dict[str, Timings], bound_ms: float) -> list[Figure]:
    """Each ONNX Runtime path's p50 over the one-core fp32 FLOP bound (``bound_ms``), measured in
    the same run: above 1, fp32 on one core is slower than its arithmetic allows; an int8 or
    all-cores path below 1 is doing what one fp32 core cannot."""
    return [Figure(f"latency p50 over the one-core fp32 FLOP bound, {name}",
                   percentiles_ms(times[name].wall)[50] / bound_ms, "x", note=f"bound {bound_ms:.2f} ms, same run")
            for name in (ORT_ONE, ORT_ALL, INT8_ONE, INT8_ALL) if name in times]


def flop_bound() -> Figure:
    """The batch-1 ResNet18 forward at the one-thread dense matmul rate: what one core cannot beat in fp32."""
    from bench_encoder import matmul_gflops, resnet18_flops

    from pih.threads import torch_threads

    with torch_threads(1):
        gflops = matmul_gflops(n=1024, repeats=20)
    flops = resnet18_flops()
    return Figure("batch-1 ResNet18 forward at the 1-thread matmul rate (lower bound)", flops / gflops / 1e6, "ms",
                  note=f"{flops / 1e9:.2f} GFLOP / {gflops:.0f} GFLOP/s (fp32, one core)")


def summarise(times: dict[str, Timings], compile_seconds: float | None,
              loads: tuple[float, float]) -> list[Figure]:
    figures: list[Figure] = []
    for name, seconds in times.items():
        figures += _latency_figures(name, seconds)
    p_eager = percentiles_ms(times[EAGER].wall)
    best = min(times, key=lambda n: percentiles_ms(times[n].wall)[50])
    for name in (n for n in (ORT_ONE, ORT_ALL, INT8_ONE, INT8_ALL) if n in times):
        p = percentiles_ms(times[name].wall)
        figures.append(Figure(f"latency p50 speed-up, {name} over eager 1 thread", p_eager[50] / p[50], "x",
                              note=f"same run; p99 ratio {p_eager[99] / p[99]:.2f}; fastest p50: {best}"))
    if compile_seconds is not None:
        figures.append(Figure("torch.compile first call (compilation)", compile_seconds, "s"))
    figures.append(Figure("load average during the latency runs", max(loads), "processes",
                          note=f"{os.cpu_count()} cores; above ~1 the p99s measure the other processes"))
    return figures


def run() -> list[Figure]:
    from pih.export import export
    from pih.quantize import quantize_policy

    with temporary_cache(), tempfile.TemporaryDirectory(prefix="pih-bench-policy-") as tmp:
        root = Path(tmp)
        demos = tiny_dataset(root)
        run_dir = tiny_checkpoint(demos, CONTROLLER, root / "run")
        onnx_path = export(run_dir, root / "policy.onnx").out
        int8_path = quantize_policy(onnx_path, root / "policy.int8.onnx", demos).out
        figures = measure(run_dir, onnx_path, recorded_rows(demos), int8_path)
        return figures + [int8_error_figure(onnx_path, int8_path, demos)]
