"""Episode outcomes, as the paper's Table 2 counts them, plus the robot's protective stop.

Classification is a pure function of an :class:`EpisodeProgress` so it can be tested on
constructed states. Progress is folded in time order, one protective-stop window (10 ms) at a
time, and the first terminal event decides: a peg that reaches ``full_depth`` before the stop
trips is ``full``, one that trips the stop first is ``force_abort``; both in the same window
counts as ``full`` (the depth and the window's mean force are read at the same instant, the
window's end, and the peg is in). After a terminal event further updates change nothing.

- ``full``: the peg tip reached ``full_depth`` below the rim (the episode terminates).
- ``partial``: the tip went more than ``entry_depth`` below the rim inside the hole (it aligned
  and entered) but never reached ``full_depth``.
- ``touch``: the peg touched the platform but never entered the hole.
- ``force_abort``: the contact force exceeded ``force_limit`` (the episode terminates, as the
  real robot's protective stop ends an experiment).
- ``no_contact``: the peg never touched the platform.

The paper's grades (:func:`paper_grade`) are coarser and count where the peg got, not why it
stopped: ``full``; ``partial`` for a peg that entered the hole (deeper than ``entry_depth``) and
did not reach ``full_depth``, whether it then stuck or tripped the protective stop; ``touch``
for one that touched the platform without entering; ``no_contact``. The protective stop is a
separate flag (``EpisodeProgress.aborted``).
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass

from pih.errors import PihError


class Outcome(str, enum.Enum):
    FULL = "full"
    PARTIAL = "partial"
    TOUCH = "touch"
    FORCE_ABORT = "force_abort"
    NO_CONTACT = "no_contact"


OUTCOMES: tuple[str, ...] = tuple(o.value for o in Outcome)


@dataclass(frozen=True)
class OutcomeThresholds:
    """Thresholds of the outcome classes (m, N)."""

    full_depth: float = 0.012
    """Tip depth below the rim that counts as a full insertion, m (80 % of the 15 mm hole)."""
    entry_depth: float = 0.001
    """Tip depth below the rim, inside the hole, that counts as having entered, m."""
    force_limit: float = 50.0
    """Protective stop: contact force magnitude that aborts the episode, N (``inf`` disables it;
    then outcomes past a few hundred newtons mean little: a compliant grip, ``tilt``, folds and the
    encoders' tip leaves the true one by millimetres; at 50 N they agree within about 0.01 mm)."""

    def __post_init__(self) -> None:
        if not (0 < self.entry_depth < self.full_depth and math.isfinite(self.full_depth)):
            raise PihError("invalid outcome setting: need 0 < entry_depth < full_depth, finite (m)")
        if not self.force_limit > 0:  # also rejects NaN
            raise PihError("invalid outcome setting: force_limit must be positive (N)")


@dataclass(frozen=True)
class EpisodeProgress:
    """What has happened so far in an episode."""

    touched: bool = False
    max_depth: float = 0.0
    """Deepest tip position below the rim inside the hole so far, m."""
    peak_force: float = 0.0
    """Largest contact force magnitude so far, N."""
    aborted: bool = False

    def full(self, thresholds: OutcomeThresholds) -> bool:
        """Whether the tip has reached ``full_depth``."""
        return self.max_depth >= thresholds.full_depth

    def ended(self, thresholds: OutcomeThresholds) -> bool:
        """Whether a terminal event (full insertion or protective stop) has happened."""
        return self.aborted or self.full(thresholds)

    def update(self, depth: float, force: float, contact: bool, thresholds: OutcomeThresholds) -> "EpisodeProgress":
        """Fold in the next window, in time order: its end depth (m), its mean contact force (N)
        and whether there was contact. A no-op once the episode has ended (the first terminal
        event decides); reaching ``full_depth`` in the window that trips the stop counts as full."""
        if self.ended(thresholds):
            return self
        max_depth = max(self.max_depth, depth)
        return EpisodeProgress(  # every field named: the constructor, not dataclasses.replace (a hot path)
            touched=self.touched or contact,
            max_depth=max_depth,
            peak_force=max(self.peak_force, force),
            aborted=force > thresholds.force_limit and max_depth < thresholds.full_depth,
        )


def classify(progress: EpisodeProgress, thresholds: OutcomeThresholds) -> Outcome:
    """The outcome of an episode that has made ``progress``."""
    if progress.aborted:
        return Outcome.FORCE_ABORT
    if progress.max_depth >= thresholds.full_depth:
        return Outcome.FULL
    if progress.max_depth > thresholds.entry_depth:
        return Outcome.PARTIAL
    if progress.touched:
        return Outcome.TOUCH
    return Outcome.NO_CONTACT


PAPER_GRADES: tuple[str, ...] = ("full", "partial", "touch", "no_contact")
"""The paper's Table 2 grades (plus ``no_contact``, which its experiments never had)."""


def paper_grade(progress: EpisodeProgress, thresholds: OutcomeThresholds) -> str:
    """The paper's grade of an episode: where the peg got, whatever stopped it (see the module
    docstring); the protective stop is ``progress.aborted``."""
    if progress.max_depth >= thresholds.full_depth:
        return "full"
    if progress.max_depth > thresholds.entry_depth:
        return "partial"
    return "touch" if progress.touched else "no_contact"


def is_terminal(outcome: Outcome) -> bool:
    """Episodes end on a full insertion or a protective stop."""
    return outcome in (Outcome.FULL, Outcome.FORCE_ABORT)
