"""Action chunking (ACT-style, Zhao et al. 2023): how a chunk of H predicted actions is executed.

A chunked head (``pih train --chunk H``) maps the observation o_t to the next H actions
``a_t .. a_{t+H-1}`` (H, 3), metres, base frame; its loss is the mean over the H-step window of
the squared action error against the same demonstration's labels, masked past the episode's end
(:func:`pih.policies.losses.predicted_window`). It looks H steps ahead like the paper's
multi-step-ahead loss, without the EEf: the window is predicted from o_t, not rolled out.

A chunk is executed one action a step by an executor that keeps, per running episode, what the
earlier predictions said (keyed by episode index, as :class:`pih.evaluate.BatchPolicy` is):

- ``ensemble`` (ACT's temporal ensembling, :class:`TemporalEnsemble`): the network runs every
  step; the action executed at step t is the weighted mean of every still-valid prediction of
  a_t (the chunks predicted at t-H+1 .. t), with weights ``w_i = exp(-M * i)``, ``i = 0`` the
  oldest prediction (ACT's convention: a positive M weighs the older predictions more, which
  smooths; a negative one favours the newest). Weights are normalised to sum to 1.
- ``receding`` (:class:`RecedingHorizon`): the H actions of one prediction are executed in
  order, then the network predicts again, so the policy runs the network every H steps (the
  observations in between are not looked at).

Default decay :data:`DEFAULT_DECAY` = 0.1 per step: ACT's m = 0.01 spreads the weights over its
100-step chunks from 1 to exp(-0.99) = 0.37; the chunks here are an order of magnitude shorter
(the paper's loss looks 1 to 3 steps ahead; 10 steps are 0.5 s at the 20 Hz control rate), and
0.1 gives the same spread over a 10-step chunk (1 to exp(-0.9) = 0.41). For H = 2 to 4 the
weights stay within 26 % of each other: close to a plain average, as ACT's are over any short
stretch of its chunk.

A chunk of 1 is today's controller: the executor then returns each prediction as it is, and
:mod:`pih.evaluate` does not use one at all. Pure numpy: the deployment path
(:class:`pih.export.OnnxPolicy`) uses it without torch.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass
from typing import Any, Callable, Mapping, Sequence

import numpy as np

from pih.errors import PihError

ACTION_DIM = 3
CHUNK_EXECUTIONS: tuple[str, ...] = ("ensemble", "receding")
"""How a chunk is executed: temporal ensembling every step, or replaying it for H steps."""
DEFAULT_DECAY = 0.1
"""ACT's weight ``M`` per step of temporal ensembling (see the module docstring for why 0.1)."""

ChunkPredictor = Callable[[np.ndarray], np.ndarray]
"""``rows`` (n,) indices into the running batch -> their chunks (n, H, 3), metres."""


@dataclass(frozen=True)
class ChunkSpec:
    """A head's chunk and its execution: ``size`` H >= 1 actions per prediction, ``execution``
    (:data:`CHUNK_EXECUTIONS`), ``decay`` M of the ensemble weights (ignored by ``receding``)."""

    size: int = 1
    execution: str = "ensemble"
    decay: float = DEFAULT_DECAY

    def __post_init__(self) -> None:
        if isinstance(self.size, bool) or not isinstance(self.size, int) or self.size < 1:
            raise ValueError(f"chunk size must be an integer >= 1, not {self.size!r}")
        if self.execution not in CHUNK_EXECUTIONS:
            raise ValueError(f"chunk execution must be one of {', '.join(CHUNK_EXECUTIONS)}, not {self.execution!r}")
        if not math.isfinite(float(self.decay)):
            raise ValueError(f"chunk decay must be a finite number, not {self.decay!r}")

    def to_dict(self) -> dict:
        """``{"size", "execution"[, "decay"]}`` (decay for ``ensemble`` only), as config.json and the
        ONNX metadata record it."""
        d: dict[str, Any] = {"size": self.size, "execution": self.execution}
        if self.execution == "ensemble":
            d["decay"] = float(self.decay)
        return d

    @classmethod
    def from_dict(cls, d: Mapping[str, Any] | None) -> "ChunkSpec":
        """The spec :meth:`to_dict` wrote; None (a checkpoint or file from before chunking): a chunk of 1.
        ``ValueError`` / ``TypeError`` / ``KeyError`` when malformed."""
        if d is None:
            return cls()
        decay = d.get("decay")
        return cls(size=int(d["size"]), execution=str(d["execution"]),
                   decay=DEFAULT_DECAY if decay is None else float(decay))


def ensemble_weights(count: int, decay: float) -> np.ndarray:
    """ACT's weights (count,) float64, oldest prediction first: ``exp(-decay * i)`` normalised to
    sum 1 (computed relative to the largest exponent, so any finite decay stays finite)."""
    steps = np.arange(count, dtype=np.float64)
    with np.errstate(over="ignore"):  # an exponent past -1.8e308 is -inf: a weight of exactly 0
        exponent = -float(decay) * (steps if decay >= 0 else steps - (count - 1))  # <= 0, the largest exactly 0
    w = np.exp(exponent)
    return w / w.sum()


def ensemble_action(chunks: np.ndarray, decay: float) -> np.ndarray:
    """The temporally ensembled action (3,) float32 for the current step.

    ``chunks`` (n, H, 3), oldest first, the last predicted now: chunk ``i`` was predicted
    ``n - 1 - i`` steps ago, so its action for now is ``chunks[i, n - 1 - i]`` (n <= H).
    """
    n = len(chunks)
    current = np.asarray(chunks, dtype=np.float64)[np.arange(n), n - 1 - np.arange(n)]
    return (ensemble_weights(n, decay) @ current).astype(np.float32)


class _Executor:
    """Per-episode state keyed by episode index; subclasses decide what a step executes."""

    def __init__(self, spec: ChunkSpec) -> None:
        self.spec = spec
        self._state: dict[int, deque] = {}

    def reset(self, episode: int) -> None:
        """Episode ``episode`` starts: forget what earlier predictions said for it."""
        self._state[int(episode)] = deque(maxlen=self.spec.size)

    def _episode(self, episode: int) -> deque:
        try:
            return self._state[int(episode)]
        except KeyError:
            raise PihError(f"chunk executor: episode {episode} acts before it was reset") from None

    def _predict(self, predict: ChunkPredictor, rows: np.ndarray) -> np.ndarray:
        chunks = np.asarray(predict(rows))
        want = (len(rows), self.spec.size, ACTION_DIM)
        if chunks.shape != want:
            raise PihError(f"chunked policy returned predictions of shape {chunks.shape}, expected {want}")
        return chunks


class TemporalEnsemble(_Executor):
    """ACT's temporal ensembling: predict every step, execute the weighted mean of the valid predictions."""

    def act(self, episodes: Sequence[int], predict: ChunkPredictor) -> np.ndarray:
        """Actions (B, 3) float32 for the running ``episodes``; ``predict`` is called once, on every row."""
        chunks = self._predict(predict, np.arange(len(episodes)))
        out = np.empty((len(episodes), ACTION_DIM), np.float32)
        for row, episode in enumerate(episodes):
            past = self._episode(episode)
            past.append(chunks[row])  # maxlen H: a prediction older than H - 1 steps has no action for now
            out[row] = ensemble_action(np.stack(past), self.spec.decay)
        return out


class RecedingHorizon(_Executor):
    """Receding horizon: execute one prediction's H actions, then predict again (the network runs every H steps)."""

    def act(self, episodes: Sequence[int], predict: ChunkPredictor) -> np.ndarray:
        """Actions (B, 3) float32; ``predict`` is called only for the rows whose chunk is used up (if any)."""
        queues = [self._episode(e) for e in episodes]
        empty = np.array([row for row, queue in enumerate(queues) if not queue], dtype=np.int64)
        if len(empty):
            for row, chunk in zip(empty, self._predict(predict, empty)):
                queues[row].extend(np.asarray(chunk, np.float32))
        return np.stack([queue.popleft() for queue in queues]).astype(np.float32, copy=False)


def make_executor(spec: ChunkSpec) -> TemporalEnsemble | RecedingHorizon:
    """The executor ``spec.execution`` names."""
    return TemporalEnsemble(spec) if spec.execution == "ensemble" else RecedingHorizon(spec)


def _rows(obs: Mapping[str, np.ndarray], rows: np.ndarray, batch: int) -> Mapping[str, np.ndarray]:
    """``obs`` restricted to ``rows`` (the same arrays when every row is asked for)."""
    if len(rows) == batch and np.array_equal(rows, np.arange(batch)):
        return obs
    return {k: np.asarray(v)[rows] for k, v in obs.items()}


class ChunkedPolicy:
    """A chunked head as a :class:`pih.evaluate.BatchPolicy`: ``predict`` (stacked observations ->
    chunks (B, H, 3), metres: a checkpoint's or an ONNX file's forward) through the executor of
    ``spec``, one state per episode (``reset`` clears it)."""

    def __init__(self, predict: Callable[[Mapping[str, np.ndarray]], np.ndarray], keys: tuple[str, ...],
                 spec: ChunkSpec) -> None:
        self.keys = keys
        self.spec = spec
        self._predict = predict
        self._executor = make_executor(spec)

    def reset(self, episode: int, obs: Mapping[str, np.ndarray], info: Mapping[str, Any]) -> None:
        """Episode ``episode`` starts: its executor forgets the chunks of the episode before."""
        self._executor.reset(episode)

    def act(self, obs: Mapping[str, np.ndarray], episodes: Sequence[int]) -> np.ndarray:
        """Actions (B, 3) float32, metres, for the running ``episodes``."""
        batch = len(episodes)
        return self._executor.act(episodes, lambda rows: self._predict(_rows(obs, rows, batch)))
