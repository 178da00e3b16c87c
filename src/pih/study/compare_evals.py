"""Two policies' evaluation records side by side, paired (``pih compare A.json B.json``).

``pih eval --json`` records each episode's reset ``seed``, derived from the evaluation seed and
the episode's index, so two evaluations with the same seed and episode count start every
insertion from the same initial condition: the fp32 and int8 files of one checkpoint, or a
checkpoint and its exported file. Each side may be several records (one per training seed): the
two-way bootstrap of :mod:`pih.study.stats` then resamples the seeds and, apart from them, the
initial conditions they share, as the study's questions do.

Records pair by their ``training_seed`` where every record of both sides has one (each seed once
per side, the same seeds on both; the order given is then free), else in the order given, and a
pair whose recorded seeds differ is refused. The pairing is checked, not assumed: each record
pair must hold the same episodes from the same reset seeds and with the hole at the same place
(one seed under ``--hole fixed`` and ``random`` gives the same start relative to the hole, not the
same hole), else :class:`PihError` names the first that differs. Besides full insertion, the other outcome classes of both sides are reported
(a reduced-precision policy that fails differently, by force aborts rather than timeouts, is worth
seeing).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from pih.envs.outcomes import OUTCOMES
from pih.errors import PihError, is_integer
from pih.io import read_json
from pih.study import stats

EVAL_FORMAT = "pih-eval"
"""The ``format`` of a ``pih eval --json`` record."""


@dataclass(frozen=True)
class EvalRecord:
    """What :func:`compare_evaluations` reads of one ``pih eval --json`` record."""

    path: Path
    policy: str
    episodes: list[dict]
    """Episodes in index order: ``episode``, reset ``seed``, ``outcome``, ``hole`` (the recorded
    hole position, m; None in a record without one)."""
    training_seed: int | None = None
    """The policy's training seed (None: the expert, or a record written before pih recorded it)."""


@dataclass(frozen=True)
class EvalComparison:
    """Everything ``pih compare`` reports of two evaluation groups."""

    a: tuple[EvalRecord, ...]
    b: tuple[EvalRecord, ...]
    effect: stats.PairedEffect
    """``a`` of the effect is side B, ``b`` side A: ``effect.effect`` is B - A in points."""
    outcomes_a: dict[str, float]
    """Percent of side A's episodes per outcome class (:data:`pih.envs.outcomes.OUTCOMES`)."""
    outcomes_b: dict[str, float]

    def line(self) -> str:
        """One summary line."""
        e = self.effect
        return (f"B - A {e.effect:+.1f} points [{e.low:+.1f}, {e.high:+.1f}] over {e.n} paired insertions "
                f"({e.seeds} record pair(s) x {e.initial_conditions}); A {e.b_full:.1f} %, B {e.a_full:.1f} %, "
                f"McNemar p = {e.p_exact:.2g}")


def is_eval_side(arg: str) -> bool:
    """Whether a ``pih compare`` argument names evaluation records (``.json`` files, comma-separated)
    rather than a study folder."""
    return all(part.strip().endswith(".json") for part in arg.split(","))


def eval_record(doc: Any, path: Path) -> EvalRecord:
    """What the comparison reads of ``doc``, an evaluation record (:func:`pih.evaluate.evaluate`'s,
    or a ``pih eval --json`` file's) found at ``path``; :class:`PihError` when it is not one."""
    if not isinstance(doc, dict) or doc.get("format") != EVAL_FORMAT or not isinstance(doc.get("episodes"), list):
        raise PihError(f"{path} is not a `pih eval --json` record (format {EVAL_FORMAT!r} with episodes)")
    try:
        episodes = sorted(({"episode": int(e["episode"]), "seed": e.get("seed"), "outcome": str(e["outcome"]),
                            "hole": e.get("hole_position")} for e in doc["episodes"]), key=lambda e: e["episode"])
    except (KeyError, TypeError, ValueError) as exc:
        raise PihError(f"{path}: an episode lacks its index or outcome ({exc})") from exc
    if not episodes:
        raise PihError(f"{path} holds no episodes")
    unknown = next((e for e in episodes if e["outcome"] not in OUTCOMES), None)
    if unknown is not None:  # it would count as a failure, silently
        raise PihError(f"{path}: episode {unknown['episode']} has outcome {unknown['outcome']!r}, not one of "
                       f"{', '.join(OUTCOMES)}")
    seed = doc.get("training_seed")
    if seed is not None and not is_integer(seed):
        raise PihError(f"{path}: training_seed {seed!r} is not an integer")
    return EvalRecord(Path(path), str(doc.get("policy", "?")), episodes, seed)


def load_evaluations(arg: str) -> tuple[EvalRecord, ...]:
    """The records of one side: ``arg`` is one ``pih eval --json`` file or several, comma-separated
    (one per training seed); :class:`PihError` when one is missing or not an evaluation record."""
    paths = [Path(part.strip()) for part in arg.split(",")]
    return tuple(eval_record(read_json(path, "evaluation record"), path) for path in paths)


def pair_records(a: Sequence[EvalRecord],
                 b: Sequence[EvalRecord]) -> tuple[tuple[EvalRecord, ...], tuple[EvalRecord, ...]]:
    """Side B's records in the order that pairs them with side A's: by training seed where every
    record has one, else as given; :class:`PihError` when the sides cannot be paired (other counts,
    a seed twice on one side, seeds on one side that the other lacks, a pair of other seeds)."""
    if len(a) != len(b):
        raise PihError(f"A has {len(a)} evaluation record(s) and B {len(b)}: give one per training seed on each side, "
                       "in the same order")
    if all(r.training_seed is not None for r in (*a, *b)):
        for side, records in (("A", a), ("B", b)):
            seeds = [r.training_seed for r in records]
            if len(set(seeds)) != len(seeds):
                twice = next(s for s in seeds if seeds.count(s) > 1)
                raise PihError(f"side {side} has two records of training seed {twice}: give one per training seed")
        by_seed = {r.training_seed: r for r in b}
        missing = [r for r in a if r.training_seed not in by_seed]
        if missing:
            raise PihError(f"{missing[0].path} is of training seed {missing[0].training_seed} and side B has no record "
                           f"of it (B's seeds: {sorted(by_seed)}): give the same training seeds on both sides")
        return tuple(a), tuple(by_seed[r.training_seed] for r in a)
    for ra, rb in zip(a, b):
        if None not in (ra.training_seed, rb.training_seed) and ra.training_seed != rb.training_seed:
            raise PihError(f"{ra.path} is of training seed {ra.training_seed} and {rb.path} of {rb.training_seed}: "
                           "give the records of one training seed in the same place on both sides")
    return tuple(a), tuple(b)


def _check_pairs(a: Sequence[EvalRecord], b: Sequence[EvalRecord]) -> None:
    for ra, rb in zip(a, b):
        if len(ra.episodes) != len(rb.episodes):
            raise PihError(f"{ra.path} has {len(ra.episodes)} episodes and {rb.path} {len(rb.episodes)}: "
                           "evaluate both with the same --episodes and --seed")
        for ea, eb in zip(ra.episodes, rb.episodes):
            if (ea["episode"], ea["seed"]) != (eb["episode"], eb["seed"]):
                raise PihError(f"{ra.path} and {rb.path}: episode {ea['episode']} starts from another initial "
                               "condition; evaluate both with the same --seed")
            if _other_hole(ea["hole"], eb["hole"]):
                raise PihError(f"{ra.path} and {rb.path}: episode {ea['episode']} has its hole elsewhere "
                               f"({_mm(ea['hole'])} against {_mm(eb['hole'])} mm); evaluate both with the same --hole")


def _other_hole(a: Any, b: Any) -> bool:
    """Whether two episodes' recorded hole positions (m) differ by more than a micrometre (records
    without one are not checked)."""
    if a is None or b is None:
        return False
    try:
        xa, xb = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
    except (TypeError, ValueError):
        return a != b
    return xa.shape != xb.shape or not np.allclose(xa, xb, rtol=0.0, atol=1e-6)


def _mm(xyz: Any) -> str:
    try:
        return "(" + ", ".join(f"{1000 * float(v):.1f}" for v in xyz) + ")"
    except (TypeError, ValueError):
        return repr(xyz)


def _outcome_percent(records: Sequence[EvalRecord]) -> dict[str, float]:
    outcomes = [e["outcome"] for r in records for e in r.episodes]
    return {o: 100.0 * outcomes.count(o) / len(outcomes) for o in OUTCOMES}


def _full(records: Sequence[EvalRecord]) -> np.ndarray:
    """Full insertions (1) and the rest (0), (records, episodes)."""
    return np.array([[e["outcome"] == "full" for e in r.episodes] for r in records], dtype=float)


def _names(records: Sequence[EvalRecord]) -> str:
    return ", ".join(f"`{r.path}` ({r.policy})" for r in records)


def compare_evaluations(a: Sequence[EvalRecord], b: Sequence[EvalRecord],
                        resamples: int = stats.RESAMPLES) -> EvalComparison:
    """Pair side A's records with side B's (:func:`pair_records`), then episode by episode; B - A.
    The comparison's ``b`` holds B's records in the paired order."""
    a, b = pair_records(a, b)
    _check_pairs(a, b)
    effect = stats.paired_effect(_full(b), _full(a), resamples)
    return EvalComparison(tuple(a), tuple(b), effect, _outcome_percent(a), _outcome_percent(b))


def evaluations_markdown(c: EvalComparison) -> str:
    """The comparison as Markdown: both sides, the paired change and each side's outcome classes."""
    e = c.effect
    out = ["# Evaluation B against evaluation A (B - A, paired)", "", f"- A: {_names(c.a)}", f"- B: {_names(c.b)}", "",
           f"{e.n} paired insertions ({e.seeds} record pair(s) x {e.initial_conditions} initial conditions): "
           f"A {e.b_full:.1f} %, B {e.a_full:.1f} %, **B - A {e.effect:+.1f}** [{e.low:+.1f}, {e.high:+.1f}] points, "
           "two-way bootstrap (record pairs, and the initial conditions they share), 95 % "
           f"(B only {e.a_only}, A only {e.b_only}; McNemar p = {e.p_exact:.2g}).", "",
           "| Side | " + " | ".join(f"{o} %" for o in OUTCOMES) + " |", "|---|" + "---|" * len(OUTCOMES)]
    for side, percent in (("A", c.outcomes_a), ("B", c.outcomes_b)):
        out.append(f"| {side} | " + " | ".join(f"{percent[o]:.1f}" for o in OUTCOMES) + " |")
    return "\n".join(out) + "\n"


def evaluations_json(c: EvalComparison) -> dict:
    """The comparison as a JSON-able dict (``pih compare --json``)."""
    return {"format": "pih-compare-evals", "format_version": 1, "a": [str(r.path) for r in c.a],
            "b": [str(r.path) for r in c.b], "b_minus_a": c.effect.to_dict(),
            "outcomes_percent": {"a": c.outcomes_a, "b": c.outcomes_b}}
