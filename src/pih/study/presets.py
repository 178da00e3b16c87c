"""Named sizes of the study (``pih reproduce --preset``): how many demos, epochs and insertions.

- ``paper``: the paper's protocol: 1000 demonstrations, 20 insertions per network and protocol,
  the ``sim`` (pre-trained, frozen) encoder. The target is at most 30 minutes on 2 CPU cores.
- ``quick``: the same pipeline in a few minutes (fewer demos, epochs and insertions); the ``sim``
  encoder is pre-trained once and cached, so only the first run pays for it.
- ``thorough``: the study that decides: ``paper``'s data, encoder and training (its seed-0
  networks are reused), 3 training seeds (0, 1, 2) x 50 insertions per network and protocol, every
  network facing the same 50 initial conditions, and the confounder rows (other encoders, 1-step
  checkpoint selection) for the goal-independent controllers. About an hour on 2 cores cold.
- ``smoke``: seconds to a minute, for tests: a handful of demos, 1-2 epochs, 2 short insertions,
  a fixed ``random`` encoder (no pre-training). Its numbers mean nothing; its files are complete.

A :class:`StudySettings` is a preset with the user's overrides (``--seeds``, ``--episodes``,
``--epochs``);
every field that changes a result enters the task keys (:mod:`pih.study.tasks`).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from pathlib import Path

from pih.errors import PihError


@dataclass(frozen=True)
class StudySettings:
    """Everything that decides the study's results (paths and executors do not)."""

    preset: str
    demos: int
    """Expert demonstrations collected with the hole at the training location."""
    collect_seed: int = 0
    encoder_weights: str = "sim"
    """Frozen ResNet18 weights of every image controller (``sim``, ``random``, ``imagenet``, a file)."""
    epochs: int = 200
    patience: int = 20
    batch_size: int = 256
    lr: float = 1e-3
    hidden: int = 256
    eef_epochs: int = 200
    """Epochs of the EEf rollout model (an ee -> action MLP: cheap, trained to convergence)."""
    seeds: int = 1
    """Training seeds per network (0 .. seeds-1); the table pools them."""
    episodes: int = 20
    """Insertions per network and protocol (the paper's 20)."""
    eval_seed: int = 1
    """Evaluation seed shared by every network: all face the same initial conditions."""
    eval_batch: int = 10
    """Envs stepped in lockstep per evaluation chunk; results depend on it, so a row is re-checked
    with ``pih eval --episodes N --seed eval_seed --batch eval_batch --trace failures`` (and ``--max-steps``)."""
    max_steps: int | None = None
    """Episode step limit at evaluation (None: the env's 150 steps)."""
    trajectory_offset: tuple[float, float] = (0.015, 0.015)
    """Initial tip offset from the hole of the trajectory figure's episodes, m (top right)."""
    reference: bool = True
    """Also evaluate the scripted expert (privileged hole position) as a reference row."""
    trace: str = "failures"
    """Per-step traces kept in the evaluation records (:data:`pih.evaluate.TRACE_MODES`): every
    failure and the first few successes by default, for the failure classes of the report."""
    confounders: bool = False
    """Add the confounder rows beyond the paper (:func:`pih.study.tasks.confounder_networks`)."""
    confounder_encoders: tuple[str, ...] = ("random", "ssl")
    """Encoders of the confounder rows, beside the study's own."""
    imagenet_sha256: str | None = None
    """SHA-256 of the ImageNet ResNet18 weights file given to ``pih reproduce --imagenet-weights``
    (None: none given); with confounders on it adds ``imagenet`` rows (the paper's encoder)."""

    remedies: tuple[str, ...] = ()
    """Remedy rows beyond the paper (:mod:`pih.study.remedies`, ``pih reproduce --remedies``)."""
    conditions: str = "ideal"
    """Testbed conditions of the collections and evaluations (:mod:`pih.envs.conditions`,
    ``pih reproduce --conditions``); only a non-ideal set enters the settings' JSON and the tasks' params."""

    def __post_init__(self) -> None:
        from pih.envs.conditions import CONDITIONS

        object.__setattr__(self, "remedies", tuple(self.remedies))
        checks = [
            (self.demos >= 5, "demos must be >= 5 (the 60/20/20 split needs a demo in each part)"),
            (self.epochs >= 1 and self.eef_epochs >= 1, "epochs must be >= 1"),
            (self.patience >= 1, "patience must be >= 1"),
            (self.seeds >= 1, "seeds must be >= 1"),
            (self.episodes >= 1, "episodes must be >= 1"),
            (self.eval_batch >= 1, "eval_batch must be >= 1"),
            (self.max_steps is None or self.max_steps >= 1, "max_steps must be >= 1"),
            (self.conditions in CONDITIONS, f"conditions must be one of {', '.join(CONDITIONS)}"),
        ]
        for ok, message in checks:
            if not ok:
                raise PihError(f"invalid study setting: {message}")

    @property
    def confounder_encoder_list(self) -> tuple[str, ...]:
        """The confounder rows' encoders: ``confounder_encoders``, plus ``imagenet`` when its
        weights file was given."""
        extra = ("imagenet",) if self.imagenet_sha256 and "imagenet" not in self.confounder_encoders else ()
        return self.confounder_encoders + extra

    def to_dict(self) -> dict:
        """JSON-ready dict (study.json, results.json ``settings``); ``conditions`` only when not ``ideal``."""
        d = dataclasses.asdict(self)
        d["trajectory_offset"] = list(self.trajectory_offset)
        d["confounder_encoders"] = list(self.confounder_encoders)
        d["remedies"] = list(self.remedies)
        if self.conditions == "ideal":  # the studies before condition sets keep their settings' JSON
            del d["conditions"]
        return d


CONFOUNDER_CONTROLLERS: tuple[str, ...] = ("resnet", "resnet+ft", "resnet+ft-feat")
"""The goal-independent controllers whose confounder rows ``thorough`` adds (x.1, x.4, x.7)."""

EVAL_BATCH = 20
"""Lockstep envs per evaluation chunk in the quick and paper studies: a whole 20-insertion
evaluation is one batched chunk (the study already runs one evaluation per core, so a bigger
batch beats splitting one evaluation over processes); ``pih eval --batch 20`` reproduces a row."""

PRESETS: dict[str, StudySettings] = {
    "smoke": StudySettings(
        preset="smoke", demos=10, encoder_weights="random", epochs=2, patience=2, eef_epochs=2,
        episodes=2, max_steps=15, reference=True,
    ),
    "quick": StudySettings(
        preset="quick", demos=150, encoder_weights="sim", epochs=60, patience=10, eef_epochs=100, episodes=10,
        eval_batch=EVAL_BATCH,
    ),
    "paper": StudySettings(
        preset="paper", demos=1000, encoder_weights="sim", epochs=100, patience=20, eef_epochs=100, episodes=20,
        eval_batch=EVAL_BATCH,
    ),
    "thorough": StudySettings(
        preset="thorough", demos=1000, encoder_weights="sim", epochs=100, patience=20, eef_epochs=100, episodes=50,
        seeds=3, eval_batch=25, confounders=True,
    ),
}
"""The named presets; ``pih reproduce --preset NAME``."""


def resolve(preset: str, seeds: int | None = None, episodes: int | None = None,
            imagenet_weights: Path | None = None, remedies: tuple[str, ...] = (),
            conditions: str = "ideal", epochs: int | None = None) -> StudySettings:
    """The preset called ``preset`` with the given overrides; :class:`PihError` for an unknown
    name, a bad override, or for an ``imagenet_weights`` file that is missing, is not a ResNet18
    state dict, or is given to a preset without confounder rows. ``epochs``: the controllers'
    training epochs (the cosine schedule spans them; the EEf keeps the preset's ``eef_epochs``)."""
    if preset not in PRESETS:
        raise PihError(f"unknown preset {preset!r}; choose one of: {', '.join(PRESETS)}")
    overrides = {"seeds": seeds, "episodes": episodes, "epochs": epochs}
    changes: dict = {k: v for k, v in overrides.items() if v is not None}
    if remedies:
        changes["remedies"] = tuple(remedies)
    if conditions != "ideal":
        from pih.envs.conditions import get_conditions

        changes["conditions"] = get_conditions(conditions).name
    if imagenet_weights is not None:
        if not PRESETS[preset].confounders:
            raise PihError(f"--imagenet-weights adds confounder rows, which preset {preset!r} has none of; "
                           "use --preset thorough")
        changes["imagenet_sha256"] = check_weights_file(Path(imagenet_weights))
    return dataclasses.replace(PRESETS[preset], **changes)


def check_weights_file(path: Path) -> str:
    """SHA-256 of a ResNet18 weights file that loads into the image encoder; :class:`PihError` otherwise."""
    from pih.policies.encoders import EncoderWeights, file_sha256

    if not path.is_file():
        raise PihError(f"--imagenet-weights {path}: no such file")
    sha = file_sha256(path)
    try:
        EncoderWeights(str(path), f"file-{sha[:16]}", path.resolve()).build()
    except PihError as exc:
        raise PihError(f"--imagenet-weights {path}: {str(exc).splitlines()[0]}") from exc
    return sha
