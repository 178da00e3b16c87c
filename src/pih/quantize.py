"""Reduced-precision exports: an fp32 ONNX policy (:mod:`pih.export`) quantised to int8.

``int8``: ONNX Runtime's static quantisation (``onnxruntime.quantization.quantize_static``) in
QDQ format, weights int8 per output channel, activations uint8 per tensor, calibrated (min/max)
on recorded observations of the training split of the checkpoint's own demonstrations (the
images, F/T and tip positions the controller was trained on), so the activation ranges are the
ones the controller meets. ONNX Runtime runs the quantised convolutions with its int8 kernels
(AMX / VNNI where the CPU has them). The fp32 graph's uint8 image input, its casts and the
normalisation stay as they are; only the image trunk is quantised (below).

Weights are signed int8 where the CPU has an exact int8 dot product (VNNI or AMX) and unsigned
uint8 elsewhere, 8 bits both (:func:`int8_weights`). Without VNNI, x86 kernels for uint8
activations x int8 weights add pairs of products in saturating 16-bit lanes (``vpmaddubsw``), so
full-range int8 weights overflow them; ONNX Runtime's uint8 x uint8 kernels widen to 16 bits
first and sum exactly. Until 2026-12-17 evening such CPUs took 7-bit int8 weights
(``reduce_range``) instead, and on the AVX2 VM those cost closed-loop insertions the open-loop
check did not see: the `thorough` study's 1.4 (`resnet+ft`, raw F/T; image trunk in int8, 100
paired insertions, hole random) lost -14 and -11 points at seeds 0 and 2 and -28 at seed 1 with the
hole fixed, where uint8 weights gave +6, +3 and +3 (1.7 seed 0: +1), with the whole trunk within
the 0.2 mm check (p99 0.16 to 0.19 mm, against 0.24 to 0.37 mm for 7 bits) for about 0.4 ms more
a call on both cores (4.28 against 3.87 ms p50, alternated). The choice is the exporting machine's,
made for the CPU the policy will run on when that is the same one, and is recorded in the file's
metadata (``int8_weights``).

``bf16`` is not offered: ONNX Runtime's CPU execution provider has no bfloat16 arithmetic
kernels (a bf16 graph with compute ops fails to load; onnxruntime issue #28768), so a bf16 ONNX
file could not run where ``OnnxPolicy`` runs.

What is quantised: the image encoder's ResNet18 trunk alone (:data:`PLANS`), the network's
arithmetic. The F/T and tip inputs, their normalisation, the feature MLP, the head and the action
stay fp32, because static quantisation gives every tensor it touches the range calibration saw:
quantising the whole graph put quantise / dequantise pairs on the normalised F/T input, the
concatenations and the action, which clamped the F/T readings to the demonstrations' range (a few
newtons, where closed-loop contact reaches 60 N). On the AVX2 VM such an export of the `thorough`
study's 1.7 (`resnet+ft-feat`; its first convolution and its four fully connected layers in fp32,
the tensors between them quantised; 3 training seeds x 100 insertions from the same initial
conditions, `pih eval --onnx`) inserted 80.7 % against fp32's 85.7 %, -5.0 points [-10.0, -0.7]
(McNemar p = 0.014), its force aborts 5 -> 16 %, while its open-loop action error (p99 0.15 to
0.17 mm on the test split, whose forces are the demonstrations') passed the check.

Correctness: :func:`action_error` compares the quantised policy with the fp32 one on recorded
observations (the test split) in millimetres, and a result whose 99th-percentile action error
exceeds :data:`INT8_P99_TOLERANCE_MM` is not kept. :func:`quantize_policy` tries the plans of
:data:`PLANS` in order and keeps the first within the tolerance: the whole trunk in int8, then the
trunk with its first convolution in fp32 (its input, the normalised image, is quantised per tensor
over three channels: on the AVX2 VM, with the 7-bit weights of the time, that input's error alone
took 1.7's p99 from 0.16 to 0.24 mm; the fallback costs about 0.3 ms a call there). With 8-bit
weights the input is no longer what the fallback removes: an exact input (the raw pixels at scale
1, padded with integers, the normalisation folded into the weights) gave 1.7 seed 1 p99 0.220 mm
against 0.209 for the plain trunk and 0.179 with the stem in fp32, so it is not used.
A controller neither plan fits, or one without an image, is refused with one line. The file's
metadata names the plan (``int8_plan``). Passing this check is not enough to deploy: ``pih export
--precision int8`` also checks the file in closed loop (:mod:`pih.closed_loop_check`), and by hand
it is ``pih eval --onnx`` of both files with one seed (the same initial conditions), then ``pih
compare FP32.json INT8.json`` (:mod:`pih.study.compare_evals`).
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator, Mapping

import numpy as np

from pih.errors import PihError

PRECISIONS: tuple[str, ...] = ("fp32", "int8")
"""What ``pih export --precision`` writes."""
CALIBRATION_SAMPLES = 256
"""Training-split observations the int8 calibration runs (evenly spaced over the split)."""
CHECK_SAMPLES = 512
"""Test-split observations the action-error check compares."""
INT8_P99_TOLERANCE_MM = 0.2
"""Largest 99th-percentile |int8 - fp32| action error accepted, mm (the radial gap is 0.35 mm,
one action at most 2 mm)."""
PLANS: tuple[str, ...] = ("trunk", "trunk-stem-fp32")
"""What :func:`quantize_policy` tries, in order (:func:`quantised_nodes`): ``trunk`` quantises
every node of the image encoder's ResNet18 trunk; ``trunk-stem-fp32`` the same but its first
convolution. Nothing outside the trunk is quantised in either."""
TRUNK_SCOPE = "/encoder/trunk/"
"""What the exported graph's node names of the image encoder's trunk contain (:mod:`pih.export`)."""


@dataclass(frozen=True)
class ActionError:
    """|quantised - fp32| actions over recorded observations, mm: max, 99th percentile and mean
    of the per-sample largest axis error, and the number of samples."""

    max_mm: float
    p99_mm: float
    mean_mm: float
    samples: int

    def to_dict(self) -> dict:
        """JSON-ready dict: ``max_mm``, ``p99_mm``, ``mean_mm`` (mm) and ``samples``."""
        return {"max_mm": self.max_mm, "p99_mm": self.p99_mm, "mean_mm": self.mean_mm, "samples": self.samples}


def recorded_observations(data: Path, split: str, keys: tuple[str, ...], count: int) -> dict[str, np.ndarray]:
    """``count`` observations (evenly spaced) of ``split`` of a demonstration file, the ``keys``
    a controller reads: ``image`` (N, 60, 60, 3) uint8, ``ft`` (N, 6), ``ee`` (N, 3) float32."""
    from pih.data.hdf5 import load_split

    arrays = load_split(data, split, keys).arrays
    n = len(arrays[keys[0]])
    if n == 0:
        raise PihError(f"{data}: the {split} split has no samples to calibrate or check with")
    rows = np.unique(np.linspace(0, n - 1, min(count, n)).astype(int))
    return {k: np.ascontiguousarray(arrays[k][rows]) for k in keys}


class _Reader:
    """ONNX Runtime's calibration reader protocol over stacked observations, a few at a time."""

    def __init__(self, observations: Mapping[str, np.ndarray], batch: int = 16) -> None:
        self._batches = self._iterate(observations, batch)

    @staticmethod
    def _iterate(observations: Mapping[str, np.ndarray], batch: int) -> Iterator[dict[str, np.ndarray]]:
        n = len(next(iter(observations.values())))
        for start in range(0, n, batch):
            yield {k: v[start:start + batch] for k, v in observations.items()}

    def get_next(self) -> dict[str, np.ndarray] | None:
        return next(self._batches, None)


WEIGHT_TYPES: tuple[str, ...] = ("int8", "uint8")
"""The weights' types an int8 export may take (:func:`int8_weights`)."""


def int8_weights(flags: frozenset[str] | None = None) -> str:
    """``int8`` where the CPU has an exact int8 dot product (:func:`pih.cpu.exact_int8_dot`), else
    ``uint8`` (whose kernels do not saturate); ``flags`` default to this machine's (unknown counts
    as no VNNI)."""
    from pih.cpu import exact_int8_dot

    return "int8" if exact_int8_dot(flags) else "uint8"


def quantised_nodes(model_path: Path, plan: str) -> list[str]:
    """Names of the nodes of the (pre-processed) fp32 model at ``model_path`` that ``plan``
    (:data:`PLANS`) quantises, in graph order; empty when the model has no image trunk."""
    import onnx

    if plan not in PLANS:
        raise ValueError(f"unknown int8 plan {plan!r}; one of {', '.join(PLANS)}")
    trunk = [n for n in onnx.load(str(model_path)).graph.node if TRUNK_SCOPE in n.name]
    if plan == "trunk-stem-fp32":
        stem = next((n for n in trunk if n.op_type == "Conv"), None)
        trunk = [n for n in trunk if n is not stem]
    return [n.name for n in trunk]


def quantize_int8(fp32_path: Path, out: Path, calibration: Mapping[str, np.ndarray], weights: str | None = None,
                  plan: str = PLANS[0]) -> list[str]:
    """Write the int8 QDQ model of ``fp32_path`` to ``out`` (the caller makes it atomic), its
    metadata kept with ``precision`` set to ``int8``, ``int8_weights`` to the weights' type
    (``weights``: one of :data:`WEIGHT_TYPES`; default :func:`int8_weights` of this machine) and
    ``int8_plan`` to ``plan``; returns the nodes it quantised. :class:`PihError` when the model has
    no image trunk (nothing the plans quantise)."""
    import tempfile

    import onnx
    from onnxruntime.quantization import CalibrationMethod, QuantFormat, QuantType, quantize_static
    from onnxruntime.quantization.shape_inference import quant_pre_process

    weights = int8_weights() if weights is None else weights
    if weights not in WEIGHT_TYPES:
        raise ValueError(f"int8 weights are one of {', '.join(WEIGHT_TYPES)}, not {weights!r}")
    with tempfile.TemporaryDirectory(prefix="pih-quant-") as tmp:
        prepared = Path(tmp) / "prepared.onnx"
        quant_pre_process(str(fp32_path), str(prepared), skip_symbolic_shape=True)
        nodes = quantised_nodes(prepared, plan)
        if not nodes:
            raise PihError(f"{fp32_path}: the controller has no image encoder, so int8 has nothing to quantise; "
                           "keep fp32")
        quantize_static(str(prepared), str(out), _Reader(calibration), quant_format=QuantFormat.QDQ,
                        per_channel=True, reduce_range=False,
                        weight_type=QuantType.QInt8 if weights == "int8" else QuantType.QUInt8, activation_type=QuantType.QUInt8,
                        calibrate_method=CalibrationMethod.MinMax, nodes_to_quantize=nodes)
    model = onnx.load(str(out))
    meta = {p.key: p.value for p in onnx.load(str(fp32_path)).metadata_props}
    meta["precision"] = "int8"
    meta["int8_weights"] = weights
    meta["int8_plan"] = plan
    onnx.helper.set_model_props(model, meta)
    onnx.save(model, str(out))
    return nodes


def action_error(reference: object, candidate: object, observations: Mapping[str, np.ndarray]) -> ActionError:
    """Per-sample largest-axis |candidate - reference| action (mm) over ``observations``; both
    policies have ``select_actions``."""
    a = np.asarray(reference.select_actions(observations), dtype=float)
    b = np.asarray(candidate.select_actions(observations), dtype=float)
    err = np.abs(a - b).reshape(len(a), -1).max(axis=1) * 1000.0  # (a chunked head: over its whole chunk)
    return ActionError(float(err.max()), float(np.percentile(err, 99)), float(err.mean()), len(err))


@dataclass(frozen=True)
class QuantSummary:
    """What :func:`quantize_policy` wrote and how far its actions are from fp32's."""

    out: Path
    precision: str
    file_bytes: int
    error: ActionError
    seconds: float
    weights: str = "int8"
    """The weights' type (:data:`WEIGHT_TYPES`)."""
    plan: str = PLANS[0]
    """The kept plan (:data:`PLANS`)."""
    rejected: tuple[tuple[str, float], ...] = ()
    """(plan, p99 action error in mm) of each plan tried before the kept one."""

    def line(self) -> str:
        """One line: the file written, its size, weights and plan, the action error against fp32 (mm), seconds."""
        e = self.error
        what = "image trunk" if self.plan == "trunk" else "image trunk but its first convolution"
        tried = "".join(f"; plan '{plan}' had p99 {p99:.3f} mm" for plan, p99 in self.rejected)
        return (f"{self.precision}: {self.out} {self.file_bytes / 1e6:.1f} MB, {self.weights} weights, "
                f"{what} in int8; action error against fp32 over "
                f"{e.samples} test-split observations: max {e.max_mm:.3f} mm, p99 {e.p99_mm:.3f} mm, "
                f"mean {e.mean_mm:.4f} mm{tried} ({self.seconds:.1f} s)")


def quantize_policy(fp32_path: Path, out: Path, data: Path) -> QuantSummary:
    """The int8 export of the fp32 ONNX policy ``fp32_path`` at ``out`` (atomically), calibrated
    on ``data``'s training split and checked on its test split: the first plan of :data:`PLANS`
    whose p99 action error is within :data:`INT8_P99_TOLERANCE_MM`; :class:`PihError` (``out``
    untouched) when none is."""
    from pih.export import OnnxPolicy
    from pih.io import atomic_path

    start = time.perf_counter()
    reference = OnnxPolicy(fp32_path)
    keys = reference.keys
    calibration = recorded_observations(data, "train", keys, CALIBRATION_SAMPLES)
    check = recorded_observations(data, "test", keys, CHECK_SAMPLES)
    weights = int8_weights()
    rejected: list[tuple[str, float]] = []
    with atomic_path(out) as tmp:
        for plan in PLANS:
            quantize_int8(fp32_path, tmp, calibration, weights, plan)
            error = action_error(reference, OnnxPolicy(tmp), check)
            if error.p99_mm <= INT8_P99_TOLERANCE_MM:
                break
            rejected.append((plan, error.p99_mm))
        else:
            tried = ", ".join(f"{p99:.3f} mm ({plan})" for plan, p99 in rejected)
            raise PihError(f"int8 export disagrees with fp32: p99 action error {tried} > {INT8_P99_TOLERANCE_MM} mm "
                           f"on {error.samples} test-split observations; keep fp32")
    return QuantSummary(out, "int8", out.stat().st_size, error, time.perf_counter() - start, weights, plan,
                        tuple(rejected))
