"""DAgger (Ross et al. 2011): roll out the learned policy, label what it visits with the expert, retrain.

Round 0 trains on the expert's demonstrations. Round ``r >= 1`` rolls out ``episodes`` insertions
with round ``r - 1``'s controller, where each step executes the expert's action with probability
``beta_r = beta * beta_decay ** (r - 1)`` and the controller's otherwise (the beta mixture), labels
every visited state with the force-aware expert (:func:`pih.force_expert.label`, a function of the
measured tip, the servo's set-point and the F/T reading, so it can label any state the policy
reaches), appends those episodes to the training split of the aggregate, and trains round ``r``
from scratch on demos + every rollout so far, as in the original algorithm.

Output folder ``out``::

    round_0/          run folder of ``pih train`` on the demonstrations
    data_<r>.hdf5     the aggregate after round r's rollouts: a valid pih demonstration file
                      (root attribute ``dagger``: the settings and the rounds so far)
    round_<r>/        run folder trained on data_<r>.hdf5
    dagger.json       per round: the rollouts' outcomes under the mixture, samples, losses

In the aggregate a rollout episode's ``actions`` are the expert's labels for the states the
mixture visited, ``executed_actions`` what was executed, ``outcome`` what the mixture achieved;
the rollouts are in the ``train`` mask whatever their outcome (the labels are the expert's), the
``valid`` and ``test`` masks stay the demonstrations' so the losses of every round compare. A
finished round is kept when the command is run again with the same rollout settings, and an
interrupted one continues: its aggregate, once written, is kept and its training resumes from the
last finished epoch (``pih train --resume``); other settings are refused, :func:`_check_continuable`.

Rollout episode ``i`` of round ``r`` resets the env and draws its mixture from a stream of
``(seed, r, i)`` only, so a round's data are the same for any number of workers.
"""

from __future__ import annotations

import dataclasses
import json
import multiprocessing as mp
import os
import time
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterator, Sequence

import numpy as np

from pih.data.schema import Episode
from pih.errors import PihError
from pih.force_expert import ForceAwareConfig, ForceAwareExpert
from pih.io import atomic_path, read_json, remove_stale_in, write_json

DAGGER_FILE = "dagger.json"
_DAGGER_STREAM = 3
"""First word of the SeedSequence spawn key of rollouts (episodes 0, split 1, noise 2)."""


@dataclass(frozen=True)
class DaggerConfig:
    """The DAgger loop's settings; ``train`` is the :class:`pih.train.TrainConfig` of round 0
    (its ``data`` the demonstrations; ``out`` is replaced per round)."""

    train: Any
    out: Path
    rounds: int = 3
    episodes: int = 200
    """Rollouts per round."""
    beta: float = 0.5
    """Probability of executing the expert's action in round 1."""
    beta_decay: float = 0.5
    """Factor on beta per later round."""
    hole: str = "fixed"
    """Where the hole is in the rollouts: ``fixed`` (where the demos were) or ``random``."""
    seed: int = 0
    """Seed of the rollouts' resets and mixtures."""
    batch: int = 25
    """Envs stepped in lockstep per rollout chunk (one batched network forward per step); the
    chunks are fixed by it, never by the worker count."""
    expert: ForceAwareConfig = field(default_factory=ForceAwareConfig)
    max_steps: int | None = None
    """Rollout step limit (None: the env's 150 steps)."""
    round0: Path | None = None
    """A finished ``pih train`` run on the demonstrations with round 0's settings, used as round 0
    instead of training it again (a study reuses its baseline network); None: train it."""

    def __post_init__(self) -> None:
        object.__setattr__(self, "out", Path(self.out))
        checks = [
            (self.rounds >= 1, "rounds must be >= 1"), (self.episodes >= 1, "episodes per round must be >= 1"),
            (0.0 <= self.beta <= 1.0, "beta must be in [0, 1]"), (0.0 <= self.beta_decay <= 1.0,
                                                                  "beta decay must be in [0, 1]"),
            (self.hole in ("fixed", "random"), "hole must be fixed or random"),
            (self.batch >= 1, "batch must be >= 1"),
            (int(self.seed) >= 0, f"rollout seed must be >= 0, got {self.seed}"),
        ]
        for ok, message in checks:
            if not ok:
                raise PihError(f"invalid DAgger setting: {message}")

    def beta_of(self, round_: int) -> float:
        """beta of round ``round_ >= 1``."""
        return self.beta * self.beta_decay ** (round_ - 1)

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready settings (``dagger.json``'s ``settings``, the aggregate's ``dagger`` attribute);
        ``train`` and ``out`` left out, ``expert`` as a dict."""
        return {"rounds": self.rounds, "episodes": self.episodes, "beta": self.beta, "beta_decay": self.beta_decay,
                "hole": self.hole, "seed": self.seed, "batch": self.batch, "max_steps": self.max_steps, "expert": dataclasses.asdict(self.expert)}


def rollout_seed(seed: int, round_: int, index: int) -> np.random.SeedSequence:
    """The SeedSequence of rollout ``index`` of round ``round_``."""
    return np.random.SeedSequence(entropy=int(seed), spawn_key=(_DAGGER_STREAM, int(round_), int(index)))


# ------------------------------------------------------------------------------------ rollouts
@dataclass
class _Rollout:
    env: Any
    expert: ForceAwareExpert
    rng: np.random.Generator
    seed: int
    obs: dict
    info: dict
    rows: list = field(default_factory=list)
    done: bool = False


def rollout_chunk(policy: Any, env_config: Any, indices: Sequence[int], round_: int, cfg: DaggerConfig,
                  max_steps: int | None = None) -> list[tuple[int, Episode]]:
    """Roll out episodes ``indices`` of round ``round_`` in lockstep with ``policy`` (a
    :class:`pih.evaluate.BatchPolicy`) under the beta mixture; every visited state labelled by
    the force-aware expert. Returns ``(index, Episode)`` pairs in index order."""
    from pih.data.episodes import make_env

    beta = cfg.beta_of(round_)
    slots = []
    for i in indices:
        ss = rollout_seed(cfg.seed, round_, i)
        env_seed, mix_seed = ss.generate_state(2, dtype=np.uint32)
        env = make_env(env_config)
        obs, info = env.reset(seed=int(env_seed), options={"hole": cfg.hole})
        expert = ForceAwareExpert(cfg.expert, max_step=float(env.unwrapped.config.max_step))
        expert.reset(obs, info["hole_position"])
        policy.reset(i, obs, info)
        slots.append(_Rollout(env, expert, np.random.default_rng(int(mix_seed)), int(env_seed), obs, info))
    try:
        while running := [(i, s) for i, s in zip(indices, slots) if not s.done]:
            batch = {k: np.stack([s.obs[k] for _, s in running]) for k in policy.keys}
            actions = np.asarray(policy.act(batch, [i for i, _ in running]), dtype=np.float32)
            for (i, slot), action in zip(running, actions):
                _step(slot, action, beta, max_steps)
        return [(i, _episode(s)) for i, s in zip(indices, slots)]
    finally:
        for s in slots:
            s.env.close()


def _step(slot: _Rollout, policy_action: np.ndarray, beta: float, max_steps: int | None) -> None:
    env = slot.env.unwrapped
    label, phase = slot.expert.label(slot.obs, env.robot.setpoint(env.data))
    executed = label if slot.rng.random() < beta else np.clip(policy_action, -env.config.max_step, env.config.max_step)
    obs, reward, terminated, truncated, info = slot.env.step(executed)
    slot.rows.append((slot.obs, label, phase, float(reward), executed.astype(np.float32)))
    slot.obs, slot.info = obs, info
    slot.done = bool(terminated or truncated or (max_steps is not None and len(slot.rows) >= max_steps))


def _episode(slot: _Rollout) -> Episode:
    from pih.envs.peg_in_hole import PHASES

    rows, n = slot.rows, len(slot.rows)
    episode = Episode(
        image=np.stack([r[0]["image"] for r in rows]).astype(np.uint8, copy=False),
        ft=np.stack([r[0]["ft"] for r in rows]).astype(np.float32, copy=False),
        ee=np.stack([r[0]["ee"] for r in rows]).astype(np.float32, copy=False),
        actions=np.stack([r[1] for r in rows]).astype(np.float32, copy=False),
        phase=np.array([PHASES.index(r[2]) for r in rows], dtype=np.uint8),
        rewards=np.array([r[3] for r in rows], dtype=np.float32),
        dones=np.array([i == n - 1 for i in range(n)], dtype=np.uint8),
        outcome=str(slot.info["outcome"]), hole_position=np.asarray(slot.info["hole_position"], dtype=np.float64),
        seed=slot.seed, peak_force=float(slot.info["peak_force"]),
        executed_actions=np.stack([r[4] for r in rows]).astype(np.float32, copy=False),
    )
    episode.check()
    return episode


_WORKER: dict[str, Any] = {}


def _init_worker(run_dir: Path, parent: int) -> None:
    from pih.evaluate import CheckpointSource
    from pih.threads import SMALL_NETWORK_THREADS, exit_with_parent, limit_threads

    exit_with_parent(parent)
    limit_threads(SMALL_NETWORK_THREADS)
    source = CheckpointSource(Path(run_dir))
    _WORKER["policy"], _WORKER["env"] = source.load(), source.env_config()
    limit_threads(SMALL_NETWORK_THREADS)


def _worker_chunk(indices: list[int], round_: int, cfg: DaggerConfig) -> list[tuple[int, Episode]]:
    return rollout_chunk(_WORKER["policy"], _WORKER["env"], indices, round_, cfg, cfg.max_steps)


def rollouts(run_dir: Path, round_: int, cfg: DaggerConfig, workers: int,
             tick: Callable[[int], None] = lambda n: None) -> list[tuple[int, Episode]]:
    """Round ``round_``'s rollouts of the controller in ``run_dir``, on ``workers`` spawned
    processes (one torch thread each); ``(index, Episode)`` in index order."""
    parts = [list(range(s, min(s + cfg.batch, cfg.episodes))) for s in range(0, cfg.episodes, cfg.batch)]
    if workers <= 1:  # in this process (tests, or one core): the same chunks, so the same episodes
        from pih.evaluate import CheckpointSource

        source = CheckpointSource(Path(run_dir))
        policy, env_config = source.load(), source.env_config()
        out: list[tuple[int, Episode]] = []
        for p in parts:
            out += rollout_chunk(policy, env_config, p, round_, cfg, cfg.max_steps)
            tick(len(p))
        return out
    ctx = mp.get_context("spawn")
    with ProcessPoolExecutor(max_workers=max(1, min(workers, len(parts))), mp_context=ctx,
                             initializer=_init_worker, initargs=(Path(run_dir), os.getpid())) as pool:
        futures = [pool.submit(_worker_chunk, p, round_, cfg) for p in parts]
        for future in as_completed(futures):
            tick(len(future.result()))
        return [pair for f in futures for pair in f.result()]


# ------------------------------------------------------------------------------------ aggregate
def write_aggregate(path: Path, demos_path: Path, added: Sequence[Episode], info: dict[str, Any]) -> None:
    """Write ``path``: every demo of ``demos_path`` as it is, then the ``added`` rollouts (their
    indices follow the demos'), the rollouts in the train mask; root attribute ``dagger`` = ``info``."""
    import h5py

    from pih.data.hdf5 import open_demos, write_demos
    from pih.data.schema import SPLITS, demo_index, demo_name

    with h5py.File(demos_path, "r") as f:
        attrs = {k: (v.decode() if isinstance(v, bytes) else v) for k, v in f.attrs.items()}
    with open_demos(demos_path) as demos:
        masks = {s: list(demos.split(s)) for s in SPLITS}
        first = 1 + max(demo_index(n) for n in demos.demos)
        masks["train"] += [demo_name(first + k) for k in range(len(added))]
        attrs["episodes"] = len(demos.demos) + len(added)
        attrs["dagger"] = json.dumps(info)

        def episodes() -> Iterator[tuple[int, Episode]]:
            for name in demos.demos:
                yield demo_index(name), demos.episode(name)
            for k, episode in enumerate(added):
                yield first + k, episode

        with atomic_path(path) as tmp:
            write_demos(tmp, episodes(), attrs, masks)


def read_rollouts(aggregate: Path, demos_path: Path) -> list[Episode]:
    """The rollout episodes of an aggregate :func:`write_aggregate` wrote (those beyond the demos')."""
    from pih.data.hdf5 import open_demos

    with open_demos(demos_path) as demos:
        known = set(demos.demos)
    with open_demos(aggregate) as agg:
        return [agg.episode(n) for n in agg.demos if n not in known]


# ------------------------------------------------------------------------------------ the loop
def run_dagger(cfg: DaggerConfig, workers: int, progress: bool = True,
               train_fn: Callable[..., Path] | None = None) -> dict[str, Any]:
    """Run the DAgger loop of ``cfg`` (see the module docstring); returns ``dagger.json``'s content.
    ``train_fn(config, progress)`` trains one round (default :func:`pih.train.train`). The folder is
    locked while the loop writes it: a second pih dagger on the same --out is refused in one line."""
    from pih.io import check_folder, locked_folder

    check_folder(cfg.out, "--out")
    with locked_folder(cfg.out) as free:
        if not free:
            raise PihError(f"another pih dagger is writing {cfg.out}; wait for it or choose another --out")
        return _run_rounds(cfg, workers, progress, train_fn)


def _run_rounds(cfg: DaggerConfig, workers: int, progress: bool,
                train_fn: Callable[..., Path] | None) -> dict[str, Any]:
    """:func:`run_dagger`'s loop, with ``cfg.out`` locked."""
    from tqdm import tqdm

    from pih.data.demos import open_demos
    from pih.train import CONFIG_FILE, SUMMARY_FILE, ResumeRefused, train

    train_fn = train_fn or train
    out = cfg.out
    demos_path = Path(cfg.train.data)
    open_demos(demos_path).close()  # a bad file fails here, before anything is written
    _check_continuable(out, cfg)
    out.mkdir(parents=True, exist_ok=True)
    remove_stale_in(out)  # a killed aggregate write's temporary file holds nothing
    record: dict[str, Any] = {"format": "pih-dagger", "format_version": 1, "settings": cfg.to_dict(),
                              "demos": str(demos_path), "rounds": []}
    data, added, previous = demos_path, [], out
    for r in range(cfg.rounds + 1):
        run_dir = cfg.round0 if r == 0 and cfg.round0 is not None else out / f"round_{r}"
        done = (run_dir / SUMMARY_FILE).is_file()
        if r == 0 and cfg.round0 is not None and not done:
            raise PihError(f"DAgger's round 0 {run_dir} is not a finished training run")
        # an aggregate on disk is whole (written atomically) and was rolled out with these settings
        # (_check_continuable) from the kept round r - 1: a finished or interrupted round keeps it
        kept = r > 0 and (out / f"data_{r}.hdf5").is_file()
        if kept:
            data = out / f"data_{r}.hdf5"
            new = read_rollouts(data, demos_path)[len(added):]
            added += new
            outcomes, seconds = _counts([ep.outcome for ep in new]), float("nan")
        elif r > 0:
            done = False
            start = time.perf_counter()
            with tqdm(total=cfg.episodes, desc=f"dagger round {r} rollouts", disable=not progress, unit="ep") as bar:
                new = rollouts(previous, r, cfg, workers, bar.update)
            added += [ep for _, ep in new]
            data = out / f"data_{r}.hdf5"
            # paths relative to --out: the aggregate's bytes (its fingerprint, its feature cache key)
            # are the same in any folder with the same layout
            info = {**cfg.to_dict(), "round": r, "policy": os.path.relpath(previous, out),
                    "rollouts": len(added), "demos": os.path.relpath(demos_path, out)}
            write_aggregate(data, demos_path, added, info)
            outcomes = _counts([ep.outcome for _, ep in new])
            seconds = time.perf_counter() - start
        else:
            outcomes, seconds = {}, 0.0
        if not (r == 0 and cfg.round0 is not None):
            # a training killed on data still on disk continues from its last finished epoch
            resume = done or ((r == 0 or kept) and (run_dir / CONFIG_FILE).is_file())
            tc = dataclasses.replace(cfg.train, data=data, out=run_dir, resume=resume, force=not resume)
            if r > 0 and not done:
                _extend_features(tc, demos_path, progress)
            try:
                train_fn(tc, progress=progress)
            except ResumeRefused as exc:  # pih dagger has no --force: a kept round is never retrained
                raise PihError(f"cannot continue the DAgger run in {out}: {run_dir.name} was trained with other "
                               f"training settings ({', '.join(exc.changed)}); choose another --out") from exc
        previous = run_dir
        summary = read_json(run_dir / SUMMARY_FILE, what="run summary")
        record["rounds"].append({
            "round": r, "beta": cfg.beta_of(r) if r else 1.0, "rollout_outcomes": outcomes,
            "rollout_samples": int(sum(ep.num_samples for ep in added)), "rollout_seconds": None if seconds != seconds else round(seconds, 1),
            "data": str(data), "run": str(run_dir), "valid_loss": summary.get("valid_loss"),
            "test_loss": summary.get("test_loss"),
        })
        write_json(out / DAGGER_FILE, record)
    return record


_NOT_COMPARED_ON_CONTINUE = ("rounds",)
"""Settings a rerun in the same folder may change: more rounds continue the loop."""


def _check_continuable(out: Path, cfg: DaggerConfig) -> None:
    """:class:`PihError` unless ``out`` is new, empty, a DAgger run with ``cfg``'s rollout settings
    (its finished rounds are kept: they must have been drawn as ``cfg`` would draw them), or a first
    run killed in round 0 (only ``round_0/`` and temporary files); a folder pih dagger did not write
    is never written into."""
    if not out.is_dir() or not any(out.iterdir()):
        return
    if not (out / DAGGER_FILE).is_file():
        foreign = sorted(p.name for p in out.iterdir() if p.name != "round_0" and not p.name.startswith(".tmp-"))
        if foreign:
            raise PihError(f"--out {out} is not a pih dagger folder (no {DAGGER_FILE}; it holds "
                           f"{', '.join(foreign[:3])}); choose another --out")
        return
    before = read_json(out / DAGGER_FILE, what="DAgger record").get("settings") or {}
    now = json.loads(json.dumps(cfg.to_dict()))  # as dagger.json holds it (tuples as lists)
    changed = sorted(k for k in {**before, **now} if k not in _NOT_COMPARED_ON_CONTINUE and before.get(k) != now.get(k))
    if changed:
        moved = ", ".join(f"{k} {before.get(k)!r} -> {now.get(k)!r}" for k in changed)
        raise PihError(f"cannot continue the DAgger run in {out}: its rounds were rolled out with other settings "
                       f"({moved}); choose another --out")


def _extend_features(tc: Any, demos_path: Path, progress: bool) -> None:
    """Cache the aggregate's frozen-encoder features from the demos' plus its rollouts' alone
    (:func:`pih.data.features.extended_image_features`), so training does not encode the demos again."""
    from pih.data.features import extended_image_features
    from pih.policies.registry import get_controller

    if tc.finetune or not get_controller(tc.controller).image:
        return
    from pih.data.demos import open_demos
    from pih.train import run_encoder_weights

    with open_demos(demos_path) as demos:
        env_config = demos.attrs["env_config"]
    weights = run_encoder_weights(tc.encoder_weights, env_config, progress)
    extended_image_features(demos_path, tc.data, weights, progress=progress)


def _counts(outcomes: Sequence[str]) -> dict[str, int]:
    from pih.envs.outcomes import OUTCOMES

    return {o: sum(1 for x in outcomes if x == o) for o in OUTCOMES}
