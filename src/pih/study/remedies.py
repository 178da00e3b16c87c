"""The remedies for compounding error beyond the paper's multi-step loss, as study rows.

A :class:`Remedy` changes one or more of: the demonstrations (``collect``: noise injection with
the scripted or force-aware expert, :mod:`pih.data.noise`, :mod:`pih.force_expert`), the
training options (``train``: input clipping, image augmentation, action chunking), and the loop
(``dagger``: :mod:`pih.dagger`). ``pih reproduce --remedies dart,dagger,...`` adds, for every
goal-independent controller of :data:`pih.study.presets.CONFOUNDER_CONTROLLERS` at each horizon
in its :attr:`Remedy.horizons` and every training seed, a row ``<id>@remedy-<name>`` trained with
the remedy on the same data budget (1000 expert episodes; DAgger adds its rollouts, counted in
the table) and evaluated on the same initial conditions as the study's own networks, so each
remedy is a paired comparison with the paper's recipe.

Settings were chosen on development evaluation seeds (not the study's ``eval_seed``); see the
README's remedies section for what was tried.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Mapping

from pih.errors import PihError

REMEDY_HORIZONS: tuple[int, ...] = (1,)
"""Horizons every remedy's rows have (K = 1: the remedies alone); a remedy can add more
(:attr:`Remedy.horizons`: ``dart`` has K = 1, 2, 3, so the paper's multi-step claim is tested
on recovery data)."""


@dataclass(frozen=True)
class Remedy:
    """One remedy or combination: what it changes (see the module docstring)."""

    name: str
    description: str
    collect: Mapping[str, Any] = field(default_factory=dict)
    """Collection settings beyond the study's (``noise``: :class:`pih.data.noise.NoiseInjection`
    as a dict; ``expert``: ``force-aware``); empty: the study's own demonstrations. A key or expert
    the collection does not read is refused when the study is planned
    (:func:`pih.study.tasks.check_collect_settings`)."""
    train: Mapping[str, Any] = field(default_factory=dict)
    """:class:`pih.train.TrainConfig` fields beyond the study's."""
    dagger: Mapping[str, Any] = field(default_factory=dict)
    """:class:`pih.dagger.DaggerConfig` settings (rounds, episodes, beta, beta_decay, hole, seed);
    empty: no DAgger."""
    horizons: tuple[int, ...] = (1,)
    """K of the rows it gets (K > 1: trained with the multi-step loss and the EEf, as the paper's)."""
    data: str | None = None
    """Name of its demonstration file (``data/demos-<data>.hdf5``) when ``collect`` is set; remedies
    with the same collection share it."""

    @property
    def data_name(self) -> str | None:
        """Name of its own demonstration file, None when it uses the study's."""
        return (self.data or self.name) if self.collect else None


DART_SIGMA_M = 0.0003
"""Noise injection's per-axis sigma, m (0.3 mm: about the controllers' per-step action error)."""

DAGGER = {"rounds": 2, "episodes_per_demo": 0.2, "beta": 0.5, "beta_decay": 0.5, "hole": "fixed", "seed": 0}
"""DAgger's settings; rollouts per round are ``episodes_per_demo`` x the study's demonstrations
(200 for 1000), so the data budget scales with the preset."""


def dagger_settings(remedy: "Remedy", demos: int, max_steps: int | None) -> dict[str, Any]:
    """The :class:`pih.dagger.DaggerConfig` fields of ``remedy`` in a study of ``demos`` demos."""
    d = dict(remedy.dagger)
    d["episodes"] = max(1, round(d.pop("episodes_per_demo") * demos))
    return {**d, "max_steps": max_steps}

REMEDIES: dict[str, Remedy] = {r.name: r for r in (
    Remedy("dagger", "DAgger, 2 rounds x 200 rollouts, force-aware labels", dagger=DAGGER),
    Remedy("dart", "noise injection (DART, 0.3 mm per axis, every step)",
           collect={"noise": {"sigma": [DART_SIGMA_M] * 3, "episodes": 1.0, "steps": 1.0}}, data="dart",
           horizons=(1, 2, 3)),
    Remedy("clip", "F/T and tip inputs clipped to the training range", train={"input_conditioning": "clip"}),
    Remedy("shift", "random-shift image augmentation (4 cached copies, 4 px)", train={"augment": "shift"}),
    Remedy("chunk", "action chunking, H = 4, temporal ensembling", train={"chunk": 4}),
    Remedy("force-dart", "force-aware expert with noise injection (0.5 mm per axis)",
           collect={"noise": {"sigma": [0.0005] * 3, "episodes": 1.0, "steps": 1.0}, "expert": "force-aware"}),
    Remedy("dagger+dart", "DAgger on the noise-injected demonstrations",
           collect={"noise": {"sigma": [DART_SIGMA_M] * 3, "episodes": 1.0, "steps": 1.0}}, dagger=DAGGER, data="dart"),
)}
"""The remedies ``pih reproduce --remedies`` knows, by name."""


def parse_remedies(text: str | None) -> tuple[str, ...]:
    """``--remedies``: comma-separated names or ``all``; :class:`PihError` naming the valid ones."""
    if not text:
        return ()
    names = tuple(REMEDIES) if text.strip() == "all" else tuple(n.strip() for n in text.split(",") if n.strip())
    unknown = [n for n in names if n not in REMEDIES]
    if unknown:
        raise PihError(f"unknown remedy {unknown[0]!r}; choose from: {', '.join(REMEDIES)} (or all)")
    return names


def get_remedy(name: str) -> Remedy:
    """The remedy called ``name``; :class:`PihError` naming the valid ones otherwise."""
    try:
        return REMEDIES[name]
    except KeyError:
        raise PihError(f"unknown remedy {name!r}; choose from: {', '.join(REMEDIES)}") from None
