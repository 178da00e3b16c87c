"""A reduced-precision policy checked where it will be used: in closed loop, paired with fp32.

An open-loop check (:func:`pih.quantize.action_error`, the test split's recorded observations)
does not say how a controller behaves once its own actions choose the states it sees: on the
AVX2 VM the int8 files of the `thorough` study's 1.4 (`resnet+ft`, raw F/T), with the 7-bit
weights of the time, passed it at every training seed (p99 0.15 to 0.20 mm) and inserted 42.0 %
against fp32's 58.3 % in closed loop, -16.3 points [-25.0, -8.7] over 300 paired insertions,
force aborts 41 -> 57 %, while 1.7's (`resnet+ft-feat`) lost -1.7 [-5.3, +1.3]; with uint8
weights (:func:`pih.quantize.int8_weights`) the two gave +0.0 [-8.7, +8.0] and -0.3 [-3.7, +2.3]. So ``pih export --precision int8`` rolls both files out
from the same initial conditions (:func:`closed_loop_check`, ``pih eval --onnx`` of each with one
evaluation seed, the controller's own protocol) and keeps the int8 file only when its full
insertion is within :data:`MARGIN_POINTS` of fp32's on the paired estimate
(:mod:`pih.study.compare_evals`). With 100 insertions the interval is about +-6 points wide: the
check catches a loss like 1.4's, not a small one; report the interval, as the export does.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from pih.study import stats

MARGIN_POINTS = 3.0
"""Largest loss of full insertion (points, int8 - fp32, paired estimate) an int8 file may show."""
EPISODES = 100
"""Paired insertions of the check (``pih export --closed-loop``)."""
EVAL_SEED = 1
"""Evaluation seed of the check (the study's): episode ``i`` starts from the same initial condition
for both files."""
BATCH = 25
"""Envs stepped in lockstep per chunk (as the ``thorough`` study's evaluations)."""


@dataclass(frozen=True)
class ClosedLoopCheck:
    """The paired closed-loop comparison of a candidate file against its reference."""

    effect: stats.PairedEffect
    """``a`` is the candidate, ``b`` the reference: ``effect.effect`` is candidate - reference, points."""
    hole: str
    force_aborts: tuple[float, float]
    """Percent of episodes ending in the protective stop: reference, candidate."""

    @property
    def passed(self) -> bool:
        """Whether the candidate lost at most :data:`MARGIN_POINTS` points of full insertion (paired estimate)."""
        return self.effect.effect >= -MARGIN_POINTS

    def line(self) -> str:
        """One line: paired insertions, both full-insertion rates (%), the difference (points) with its
        interval, McNemar's p, the force-abort rates and the verdict."""
        e, (fa_ref, fa_new) = self.effect, self.force_aborts
        verdict = "kept" if self.passed else f"more than {MARGIN_POINTS:g} points lost"
        return (f"closed loop, {e.n} paired insertions (hole {self.hole}, seed {EVAL_SEED}): fp32 {e.b_full:.1f} %, "
                f"int8 {e.a_full:.1f} %, int8 - fp32 {e.effect:+.1f} points [{e.low:+.1f}, {e.high:+.1f}] "
                f"(McNemar p = {e.p_exact:.2g}); force aborts {fa_ref:.1f} -> {fa_new:.1f} %: {verdict}")


def closed_loop_check(reference: Path, candidate: Path, episodes: int = EPISODES, workers: int | None = None,
                      progress: bool = False) -> ClosedLoopCheck:
    """Roll out the exported files ``reference`` (fp32) and ``candidate`` (int8) for ``episodes``
    insertions each from the same initial conditions, under the controller's own protocol (hole
    random when it is goal independent, else fixed), and pair them."""
    from pih.evaluate import EvalSettings, evaluate, resolve_hole
    from pih.export import OnnxSource
    from pih.study.compare_evals import compare_evaluations, eval_record
    from pih.threads import parallel_workers

    sources = [OnnxSource(Path(reference)), OnnxSource(Path(candidate))]
    settings = EvalSettings(episodes=episodes, hole=resolve_hole("auto", sources[0]), seed=EVAL_SEED,
                            batch=min(BATCH, episodes))
    records = [eval_record(evaluate(s, settings, workers=parallel_workers(workers), progress=progress), s.path)
               for s in sources]
    comparison = compare_evaluations(records[:1], records[1:])
    return ClosedLoopCheck(comparison.effect, str(settings.hole),
                           (comparison.outcomes_a["force_abort"], comparison.outcomes_b["force_abort"]))
