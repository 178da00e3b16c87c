"""The paper's questions as paired comparisons of networks, each with an effect, an interval and
a verdict (the statistics are :mod:`pih.study.stats`).

Only what the paper compares is pooled, each claim in the direction the paper states it
(section "Results" of ``shared/seed/000_5d044796c0c4655e.txt``):

- ``horizon``: "2-step-ahead models perform much better than the models trained by the original
  1-step-ahead loss function in all the cases" and "in general, the 3-step-ahead models work
  better than the models trained by the 2-step-ahead loss": K = 2 against K = 1 and K = 3 against
  K = 1 controller by controller and pooled over the seven, K = 3 against K = 2 pooled. Each row
  under its own protocol (goal-independent ones with the hole random, ee-based ones fixed).
- ``modality``: adding F/T to vision improves on vision alone (block 1, and the best rows are
  ResNet + FT features): x.4 and x.7 against x.1 at each K, and pooled over K (hole random).
- ``raw vs features``: "the ResNet + raw sensory data controllers tend to outperform the ResNet +
  features controllers": x.2 / x.3 / x.4 against x.5 / x.6 / x.7 at each K, pooled over all nine
  pairs. (The paper's conclusion says the opposite in passing; the results section's claim is the
  one tested.)
- ``goal independence``: ee-based controllers are tied to the training location: each ee-based
  network with the hole fixed against the same network with the hole random, pooled over the
  twelve (beyond the paper, which asserted it without testing).

A comparison is made only where both sides have evaluations for the same training seeds; the
pairing is by (training seed, initial condition), which :mod:`pih.evaluate` makes identical for
every network and protocol.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, Mapping, Sequence

import numpy as np

from pih.study import stats
from pih.study.paper_table import CONTROLLER_ORDER, HORIZONS, TABLE2, network_id, paper_row

Outcomes = Callable[[str, str], Mapping[int, np.ndarray]]
"""``(network ID, protocol) -> {training seed: (N,) 0/1 full insertions by episode index}``."""


@dataclass(frozen=True)
class Side:
    """One side of a pair: a network under a protocol (``paper`` is the row's own protocol)."""

    network_id: str
    """A paper ID (``2.4``), or a confounder row's ID (``2.4@enc-random``)."""
    protocol: str = "paper"

    def resolved(self) -> tuple[str, str]:
        """``(network ID, protocol)``, ``paper`` resolved to the base row's own protocol (random or fixed)."""
        if self.protocol != "paper":
            return self.network_id, self.protocol
        base = self.network_id.split("@")[0]
        return self.network_id, "random" if paper_row(base).goal_independent else "fixed"

    def label(self) -> str:
        """The network ID, with the protocol in brackets when it is not the paper's."""
        nid, protocol = self.resolved()
        return nid if self.protocol == "paper" else f"{nid} ({protocol})"


@dataclass(frozen=True)
class Question:
    """A claim that side ``a`` beats side ``b`` (``sign`` +1) pooled over ``pairs``."""

    question: str
    label: str
    claim: str
    pairs: tuple[tuple[Side, Side], ...]
    sign: int = 1
    scope: str = "pooled"
    """``pooled`` (the paper's question) or ``per controller`` / ``per horizon`` (its parts)."""


@dataclass(frozen=True)
class Answer:
    question: Question
    effect: stats.PairedEffect
    verdict: str
    used_pairs: tuple[tuple[str, str], ...]

    def to_dict(self) -> dict:
        """JSON-ready dict (results.json ``answers``): the question's fields, ``network_pairs`` (the
        ``[a, b]`` network labels pooled), ``verdict`` and the effect's fields
        (:meth:`pih.study.stats.PairedEffect.to_dict`: ``pairs`` is their count)."""
        q = self.question
        return {"question": q.question, "label": q.label, "claim": q.claim, "scope": q.scope, "sign": q.sign,
                "network_pairs": [list(p) for p in self.used_pairs], "verdict": self.verdict, **self.effect.to_dict()}


def _nid(controller: str, k: int) -> str:
    return network_id(controller, k)


def _sub(i: int, k: int) -> str:
    return f"{k}.{i}"


def paper_questions() -> list[Question]:
    """Every comparison the report makes, pooled questions first within each topic."""
    qs: list[Question] = []
    for k in (2, 3):
        pairs = tuple((Side(_nid(c, k)), Side(_nid(c, 1))) for c in CONTROLLER_ORDER)
        qs.append(Question("horizon", f"K = {k} vs K = 1, all seven controllers",
                           f"the {k}-step-ahead loss beats the 1-step loss", pairs))
        qs += [Question("horizon", f"{a.network_id} vs {b.network_id}", f"K = {k} beats K = 1 for {c}", ((a, b),),
                        scope="per controller") for (a, b), c in zip(pairs, CONTROLLER_ORDER)]
    qs.append(Question("horizon", "K = 3 vs K = 2, all seven controllers", "the 3-step loss beats the 2-step loss",
                       tuple((Side(_nid(c, 3)), Side(_nid(c, 2))) for c in CONTROLLER_ORDER)))
    ft = tuple((Side(_sub(i, k)), Side(_sub(1, k))) for k in HORIZONS for i in (4, 7))
    qs.append(Question("modality", "vision + FT (x.4, x.7) vs vision only (x.1), K = 1, 2, 3",
                       "adding F/T to vision improves full insertion", ft))
    qs += [Question("modality", f"{_sub(4, k)}, {_sub(7, k)} vs {_sub(1, k)}", f"F/T helps at K = {k}",
                    tuple(p for p in ft if p[1].network_id == _sub(1, k)), scope="per horizon") for k in HORIZONS]
    raw = tuple((Side(_sub(r, k)), Side(_sub(f, k))) for k in HORIZONS for r, f in ((2, 5), (3, 6), (4, 7)))
    qs.append(Question("raw vs features", "raw (x.2, x.3, x.4) vs features (x.5, x.6, x.7), K = 1, 2, 3",
                       "raw sensor inputs beat learned sensor features", raw))
    qs += [Question("raw vs features", f"K = {k}", f"raw beats features at K = {k}",
                    tuple(p for p in raw if p[0].network_id.startswith(f"{k}.")), scope="per horizon") for k in HORIZONS]
    ee = tuple(r.network_id for r in TABLE2 if not r.goal_independent)
    qs.append(Question("goal independence", "ee-based networks: hole fixed vs hole random",
                       "controllers reading ee lose goal independence (fail when the hole moves)",
                       tuple((Side(n, "fixed"), Side(n, "random")) for n in ee)))
    return qs


def answer(q: Question, outcomes: Outcomes, resamples: int = stats.RESAMPLES) -> Answer | None:
    """The paired effect of ``q`` over the pairs evaluated on common seeds (None when none is)."""
    a_parts, b_parts, used = [], [], []
    for a, b in q.pairs:
        xa, xb = outcomes(*a.resolved()), outcomes(*b.resolved())
        seeds = sorted(set(xa) & set(xb))
        if not seeds or any(len(xa[s]) != len(xb[s]) for s in seeds):
            continue
        a_parts.append(np.stack([xa[s] for s in seeds]))
        b_parts.append(np.stack([xb[s] for s in seeds]))
        used.append((a.label(), b.label()))
    if not used or len({p.shape for p in a_parts}) != 1:
        return None
    effect = stats.paired_effect(np.stack(a_parts), np.stack(b_parts), resamples)
    return Answer(q, effect, stats.verdict(effect, q.sign), tuple(used))


def answers(outcomes: Outcomes, questions: Sequence[Question] | None = None,
            resamples: int = stats.RESAMPLES) -> list[Answer]:
    """Every answerable question of ``questions`` (default :func:`paper_questions`)."""
    out = []
    for q in questions or paper_questions():
        a = answer(q, outcomes, resamples)
        if a is not None:
            out.append(a)
    return out


# ---------------------------------------------------------------------------------------- confounders
def _in(variant: str, nid: str) -> str:
    """``nid`` as a row of ``variant``; 1-step selection changes nothing at K = 1 (the paper's row)."""
    if not variant or (variant == "select-1step" and nid.startswith("1.")):
        return nid
    return f"{nid}@{variant}"


def confounder_questions(variants: Sequence[str], controllers: Sequence[str]) -> list[Question]:
    """For the goal-independent ``controllers`` (x.1, x.4, x.7): the paper's horizon and modality
    questions for the study's own networks (``variant`` '') and for each confounder variant on the
    same pairs, so a moved verdict shows; then each variant against the study's networks, row by
    row pooled over K (does the confounder itself change full insertion?)."""
    subs = [CONTROLLER_ORDER.index(c) + 1 for c in controllers]
    qs: list[Question] = []
    for variant in ("", *variants):
        tag = variant or "study's networks"
        for k in (2, 3):
            qs.append(Question(f"horizon [{tag}]", f"K = {k} vs K = 1, x.{', x.'.join(map(str, subs))}",
                               f"the {k}-step-ahead loss beats the 1-step loss",
                               tuple((Side(_in(variant, _sub(i, k))), Side(_in(variant, _sub(i, 1)))) for i in subs),
                               scope="confounder"))
        ft = [i for i in subs if i != 1]
        if 1 in subs and ft:
            qs.append(Question(f"modality [{tag}]", "vision + FT vs vision only, K = 1, 2, 3",
                               "adding F/T to vision improves full insertion",
                               tuple((Side(_in(variant, _sub(i, k))), Side(_in(variant, _sub(1, k))))
                                     for k in HORIZONS for i in ft), scope="confounder"))
    for variant in variants:
        for i in subs:
            ks = (2, 3) if variant == "select-1step" else HORIZONS
            qs.append(Question(f"confounder {variant}", f"x.{i}: study's networks vs {variant}",
                               "the study's choice (sim encoder / K-step selection) beats the variant",
                               tuple((Side(_sub(i, k)), Side(_in(variant, _sub(i, k)))) for k in ks), scope="confounder"))
    return qs


# ---------------------------------------------------------------------------------------- remedies
def remedy_questions(remedies: Sequence[str], controllers: Sequence[str]) -> list[Question]:
    """Each remedy against the paper's recipe on the same network ID (paired over training seed
    and initial condition, hole random): at K = 1 pooled over ``controllers`` (x.1, x.4, x.7) and
    per controller, the claim being that the remedy raises full insertion; at each further K of
    the remedy (:attr:`pih.study.remedies.Remedy.horizons`) pooled over the controllers; and,
    within the remedy, the paper's horizon claim K = k against K = 1."""
    from pih.study.remedies import get_remedy

    subs = [CONTROLLER_ORDER.index(c) + 1 for c in controllers]
    qs: list[Question] = []
    for remedy in remedies:
        variant = f"remedy-{remedy}"
        horizons = get_remedy(remedy).horizons
        for k in horizons:
            pairs = tuple((Side(f"{_sub(i, k)}@{variant}"), Side(_sub(i, k))) for i in subs)
            at = "" if k == 1 else f" at K = {k}"
            qs.append(Question(f"remedy {remedy}", f"{remedy} vs the paper's recipe, x.{', x.'.join(map(str, subs))}{at}",
                               f"{remedy} raises full insertion{at}", pairs, scope="remedy"))
            if k == 1:
                qs += [Question(f"remedy {remedy}", f"{a.network_id} vs {b.network_id}", f"{remedy} helps {b.network_id}",
                                ((a, b),), scope="remedy per controller") for a, b in pairs]
        for k in (k for k in horizons if k > 1):
            pairs = tuple((Side(f"{_sub(i, k)}@{variant}"), Side(f"{_sub(i, 1)}@{variant}")) for i in subs)
            qs.append(Question(f"remedy {remedy}", f"K = {k} vs K = 1 with {remedy}, x.{', x.'.join(map(str, subs))}",
                               f"with {remedy}, the {k}-step loss beats the 1-step loss", pairs,
                               scope="remedy horizon"))
    return qs
