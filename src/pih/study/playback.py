"""Episodes played back for the HTML report: frames made by kinematic replay of the kept traces.

An evaluation record keeps per-step traces (:data:`pih.evaluate.TRACE_COLUMNS`; every failure
and the first few full insertions under the study's ``trace="failures"``) but no images. A frame
is made by putting the hole where the episode had it (the platform body's origin is the hole
centre, :mod:`pih.sim.scene`) and the peg tip at the traced ``tip`` (the servo's own
:meth:`pih.sim.robot.Robot.reset`: the slides' values, or the arm's inverse kinematics), then rendering the wrist camera
and a close outside view that follows the hole (:class:`pih.sim.render.LookAtCamera`). No physics
runs and the evaluation tasks are untouched. The wrist frame is the image the policy saw, up to
the trace's 0.1 micrometre rounding (a few edge pixels of 3600; tests/test_report_html.py).

Per row of the table one full insertion and one failure are replayed (:func:`row_clips`): the
first traced success by (training seed, episode), and the first traced failure of the row's most
frequent failure class (:func:`pih.study.failures.failure_mode`). An episode is subsampled to at
most :data:`MAX_FRAMES` frames (the first and the last always kept); the frames of each view are
one JPEG strip, side by side, that the page's script scrolls through.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from types import MappingProxyType
from typing import TYPE_CHECKING, Any, Iterator, Mapping, Sequence

import numpy as np

from pih.study.failures import FAILURE_MODES, failure_mode

if TYPE_CHECKING:
    from pih.study.report import Evals, Row

MAX_FRAMES = 40
"""Frames per played-back episode at most (episodes run up to 150 steps)."""

OUTSIDE_SIZE = (160, 120)
"""Outside view (width, height), pixels."""

OUTSIDE_VIEW = MappingProxyType({"distance": 0.09, "azimuth": 135.0, "elevation": -35.0})
"""The outside view's free camera: distance (m) from its aim point, :data:`LOOK_AT_HEIGHT` over the
hole's centre at the rim, and azimuth and elevation (degrees; from the +x, -y side, looking down)."""

LOOK_AT_HEIGHT = 0.008
"""Height of the outside view's aim point over the hole's rim, m (the start, 20 mm up, stays in view)."""

JPEG_QUALITY = 80

TRACE_KEYS: tuple[str, ...] = ("ft", "depth", "lateral_error", "contact_force")
"""Trace columns a clip carries for the page's charts (full length, every step)."""


@dataclass(frozen=True)
class Clip:
    """One episode replayed: ``frames`` views of it and the trace under them.

    ``wrist_jpeg`` is a (S, F * S) strip of the F wrist frames (S = the env's image size);
    ``outside_jpeg`` a (H, F * W) strip of the outside frames (:data:`OUTSIDE_SIZE`). ``rows``
    are the trace rows (row ``t`` is after step ``t``) the frames show.
    """

    network_id: str
    kind: str
    """``success`` or ``failure``."""
    seed: int
    """Training seed of the evaluation record."""
    episode: int
    outcome: str
    mode: str
    """Failure class (:data:`pih.study.failures.FAILURE_MODES`) or ``full``."""
    steps: int
    rows: tuple[int, ...]
    wrist_jpeg: bytes
    wrist_size: int
    outside_jpeg: bytes
    outside_size: tuple[int, int]
    trace: Mapping[str, list] = field(default_factory=dict)
    """:data:`TRACE_KEYS` of the episode's trace (mm, N)."""
    step_seconds: float = 0.05
    """The env's control period, s (``EnvConfig.control_period``): real time of one trace row."""


@dataclass(frozen=True)
class RowClips:
    """What a row plays back: a success and a failure, or why there is none (``*_note``)."""

    success: Clip | None
    failure: Clip | None
    success_note: str = ""
    failure_note: str = ""


def frame_rows(n: int, limit: int = MAX_FRAMES) -> list[int]:
    """At most ``limit`` of the trace rows ``0 .. n - 1``, evenly spaced, first and last kept."""
    if n <= limit:
        return list(range(n))
    return sorted({int(round(x)) for x in np.linspace(0, n - 1, limit)})


# ---------------------------------------------------------------------------------------- choosing
Pick = tuple[int, Mapping[str, Any], Mapping[str, Any]]
"""(training seed, evaluation record, episode)."""


def _traced(records: Sequence[Mapping[str, Any]], seeds: Sequence[int]) -> list[Pick]:
    order = sorted(range(len(records)), key=lambda i: seeds[i] if i < len(seeds) else i)
    return [(seeds[i] if i < len(seeds) else i, records[i], e) for i in order
            for e in sorted(records[i]["episodes"], key=lambda e: e["episode"]) if e.get("trace")]


def choose(records: Sequence[Mapping[str, Any]], seeds: Sequence[int]) -> tuple[Pick | None, Pick | None, str, str]:
    """The success and the failure to play back from a row's records, and why one is missing."""
    episodes = [e for r in records for e in r["episodes"]]
    traced = _traced(records, seeds)
    successes = [p for p in traced if p[2]["outcome"] == "full"]
    failures = [p for p in traced if p[2]["outcome"] != "full"]
    n_full = sum(e["outcome"] == "full" for e in episodes)
    n_failed = len(episodes) - n_full
    success_note = "" if successes else (
        f"no full insertion in {len(episodes)} episodes" if n_full == 0 else
        f"{n_full} full insertion(s), none traced")
    failure_note = "" if failures else (
        f"no failure in {len(episodes)} episodes" if n_failed == 0 else f"{n_failed} failure(s), none traced")
    failure = None
    if failures:
        modes = [failure_mode(p[2]) for p in failures]
        common = max(FAILURE_MODES, key=lambda m: (modes.count(m), -FAILURE_MODES.index(m)))
        failure = failures[modes.index(common)]
    return (successes[0] if successes else None), failure, success_note, failure_note


# ---------------------------------------------------------------------------------------- replay
class Replayer:
    """Renders the wrist view and the close outside view of traced poses in one env config's scene.

    The scene is an environment of that config (:class:`pih.envs.peg_in_hole.PegInHoleEnv`), so a
    replay given the episode's reset seed shows what the episode saw: the same per-episode peg
    tilt and, under domain randomisation, the same drawn look (colours, textures, light,
    distractors, camera mount error; the per-frame pixel noise is drawn afresh). The grip's hidden
    deflection is not in the trace, so a compliant peg is drawn in its rest pose."""

    def __init__(self, env_config: Any, outside_size: tuple[int, int] = OUTSIDE_SIZE) -> None:
        import dataclasses

        import mujoco

        from pih.envs.peg_in_hole import PegInHoleEnv
        from pih.sim.render import LookAtCamera
        from pih.sim.scene import NAMES

        scene = env_config.scene
        width, height = outside_size
        scene = scene.replace(render_buffer=max(scene.render_buffer, width, height))
        self._mujoco = mujoco
        self.env = PegInHoleEnv(dataclasses.replace(env_config, scene=scene, observe_image=True))
        self.model, self.data = self.env.model, self.env.data
        self._platform = self.model.body(NAMES.platform_body).id
        self._rim = scene.platform_height
        self._robot = self.env.robot
        self.wrist_size = scene.image_size
        self.outside_size = (width, height)
        self.step_seconds = float(env_config.control_period)
        """The env's control period, s: one trace row per step."""
        try:
            self._outside = LookAtCamera(self.model, height, width, **OUTSIDE_VIEW)
        except BaseException:
            self.env.close()
            raise

    def render(self, hole_xy: Sequence[float], tips: np.ndarray,
               seed: int | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Frames of the peg tip at ``tips`` (F, 3) m, base frame, over the hole at ``hole_xy``
        (x, y) m: wrist (F, S, S, 3) and outside (F, H, W, 3), uint8. ``seed``: the episode's reset
        seed, which redraws its tilt and randomised look (the env's own reset, with the hole
        given); without it the hole is placed in the scene as it is."""
        mj = self._mujoco
        if seed is not None:
            self.env.reset(seed=int(seed), options={"hole": (float(hole_xy[0]), float(hole_xy[1]))})
        else:
            self.model.body_pos[self._platform] = [hole_xy[0], hole_xy[1], 0.0]
        self._outside.look_at([hole_xy[0], hole_xy[1], self._rim + LOOK_AT_HEIGHT])
        wrist, outside = [], []
        for tip in np.asarray(tips, dtype=float):
            self._robot.reset(self.data, tip)
            mj.mj_forward(self.model, self.data)
            wrist.append(self.env.wrist_image())
            outside.append(self._outside.render(self.data))
        return np.stack(wrist), np.stack(outside)

    def close(self) -> None:
        """Close the env and the outside camera."""
        self.env.close()
        self._outside.close()

    def __enter__(self) -> "Replayer":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def strip_jpeg(frames: np.ndarray, quality: int = JPEG_QUALITY) -> bytes:
    """Frames (F, H, W, 3) uint8 side by side as one (H, F * W) JPEG."""
    import imageio.v3 as iio

    strip = np.concatenate(list(frames), axis=1)
    return bytes(iio.imwrite("<bytes>", strip, extension=".jpeg", quality=quality))


def replay(replayer: Replayer, network_id: str, kind: str, pick: Pick, max_frames: int = MAX_FRAMES) -> Clip:
    """The :class:`Clip` of one picked episode."""
    seed, _, episode = pick
    trace = episode["trace"]
    tips = np.asarray(trace["tip"], dtype=float) / 1000.0
    rows = frame_rows(len(tips), max_frames)
    wrist, outside = replayer.render(episode["hole_position"][:2], tips[rows], seed=episode.get("seed"))
    mode = failure_mode(episode)
    return Clip(network_id, kind, int(seed), int(episode["episode"]), str(episode["outcome"]), mode,
                int(episode["steps"]), tuple(rows), strip_jpeg(wrist), replayer.wrist_size, strip_jpeg(outside),
                replayer.outside_size, {k: trace[k] for k in TRACE_KEYS if k in trace}, replayer.step_seconds)


# ---------------------------------------------------------------------------------------- rows
def env_config_of(record: Mapping[str, Any]) -> Any:
    """The :class:`pih.envs.peg_in_hole.EnvConfig` an evaluation ran in (the default when the
    record does not say: results.json's copies drop it, the files under ``evals/`` keep it)."""
    from pih.envs.peg_in_hole import EnvConfig

    config = record.get("env_config")
    return EnvConfig.from_dict(config) if config else EnvConfig()


class _Replayers:
    """One :class:`Replayer` per distinct env config, made on first use, all closed at the end."""

    def __init__(self) -> None:
        self._by_key: dict[str, Replayer] = {}

    def get(self, record: Mapping[str, Any]) -> Replayer:
        import json

        key = json.dumps(record.get("env_config"), sort_keys=True)
        if key not in self._by_key:
            self._by_key[key] = Replayer(env_config_of(record))
        return self._by_key[key]

    def close(self) -> None:
        for r in self._by_key.values():
            r.close()
        self._by_key.clear()


def row_clips(rows: Sequence[Row], evals: Evals, max_frames: int = MAX_FRAMES) -> Iterator[tuple[str, RowClips]]:
    """``(row ID, RowClips)`` for every row under its own protocol, from the study's evaluation
    records (``evals``: those read from ``evals/``, which keep their env config). Raises
    :class:`pih.errors.RenderingUnavailable` when no headless OpenGL backend works."""
    replayers = _Replayers()
    try:
        for row in rows:
            records = evals.get(row.network_id, row.protocol)
            seeds = evals.seeds.get((row.network_id, row.protocol), [])
            success, failure, s_note, f_note = choose(records, seeds)
            (s_clip, s_note), (f_clip, f_note) = (
                _replay_or_note(replayers, row.network_id, kind, pick, note, max_frames)
                for kind, pick, note in (("success", success, s_note), ("failure", failure, f_note)))
            yield row.network_id, RowClips(s_clip, f_clip, s_note, f_note)
    finally:
        replayers.close()


def _replay_or_note(replayers: _Replayers, network_id: str, kind: str, pick: Pick | None, note: str,
                    max_frames: int) -> tuple[Clip | None, str]:
    """The clip of ``pick``, or None and why: a record this code cannot replay (an env config or
    a trace of another version) costs its row the clip, never the page."""
    from pih.errors import PihError, RenderingUnavailable

    if pick is None:
        return None, note
    try:
        return replay(replayers.get(pick[1]), network_id, kind, pick, max_frames), ""
    except RenderingUnavailable:
        raise
    except (PihError, KeyError, ValueError) as exc:
        return None, f"episode {pick[2].get('episode')} cannot be replayed ({type(exc).__name__}: {exc})"


def read_frames(jpeg: bytes, frames: int) -> np.ndarray:
    """A strip back as (F, H, W, 3) uint8 frames (tests, and anyone checking a page's images)."""
    import imageio.v3 as iio

    strip = np.asarray(iio.imread(jpeg, extension=".jpeg"))
    return np.stack(np.split(strip, frames, axis=1))
