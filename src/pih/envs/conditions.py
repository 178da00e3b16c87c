"""Named condition sets: which realism an environment runs with (issue 12, section 4).

A condition set is a named patch of :class:`pih.envs.peg_in_hole.EnvConfig`: it sets the sensor
chain (``ft_realism``), the domain randomisation (``domain_randomization``), the peg tilt drawn
per episode (``tilt_max_deg``), the grip's compliance (the scene's ``grip_lateral_stiffness`` and
``grip_angular_stiffness``) and the robot (``scene.robot``), and records its own name in
``EnvConfig.conditions``, so every artefact that stores its env config (demonstration files,
checkpoints, evaluation records) says which set produced it. ``pih collect --conditions``,
``pih eval --conditions`` and ``pih reproduce --conditions`` take a name from
:data:`CONDITIONS`; ``pih train`` inherits the set of its data's env config (its ``--conditions``
checks that the data was collected under the set named) and, under a set that randomises the
look, pre-trains its ``sim`` encoder on that set's images, as the study does
(:func:`pretext_env_config`).

- ``ideal``: today's testbed exactly (``apply`` to a default config gives ``EnvConfig()``).
- ``noise``: the F/T sensor's signal chain (:class:`pih.sim.ft_realism.FTRealism` defaults).
- ``visual``: domain randomisation of the wrist image (:mod:`pih.sim.randomize`).
- ``tilt``: the peg misaligned in the grip, its tilt drawn per episode uniform in [0, 2] degrees
  (any azimuth), held by a compliant grip (lateral 5000 N/m, angular 5 N*m/rad).
- ``arm6``: the 6-DoF arm (:mod:`pih.sim.arm6`) carries the hand instead of the Cartesian robot;
  the sensor and the image are the ideal ones.
- ``real``: all of them: ``noise``, ``visual``, ``tilt`` and ``arm6`` together.

Why these values. 2 degrees is the order of a parallel-jaw grasp's misalignment on a 10 mm peg;
it stays below the angle where a rigidly held peg jams at the default clearance (3.44 degrees,
tests/test_tilt.py), so the task stays feasible, but from 1.7 degrees on a centred peg touches the
wall before full depth (one-point contact at ``(c D / 2) / theta``), so contact forces and F/T
torques appear during insertion. The grip: 5000 N/m laterally, the servo's own stiffness, and
5 N*m/rad (half the stiffest a hinge may be at the 1 ms step with a 50 g peg, ~10.5 N*m/rad: a
soft-pad grasp) let the peg yield to the wall where a welded peg would press.

The scripted expert (:mod:`pih.expert`) under ``tilt``: 53 of 100 episodes (hole random, eval
seed 0) insert fully, 47 trip the protective stop. The tilt is not the cause (tilt alone, rigid
grip, up to 2 degrees: 99/100; up to 3 degrees: 100/100; lateral 5000 N/m alone: 100/100); the
angular compliance is (5 N*m/rad alone: 55/100; 10 N*m/rad: 95/100). The expert slides the peg
across the platform to the hole with ~3 N of pressure, and friction bends the grip: when its
encoders say the tip is within 0.15 mm of the centre the true tip is still 0.5 to 1.1 mm off
(median 0.64 mm in failed episodes, 0.24 mm in successful ones), on the sharp rim, and the
insert phase presses it there. A physically motivated fix, not made (the expert's behaviour on the
ideal scene must stay bit for bit): relieve the pressure and dwell at the end of alignment so the
grip springs back, or the search/wiggle of a force-aware expert.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any

from pih.envs.peg_in_hole import EnvConfig
from pih.errors import PihError
from pih.sim.ft_realism import FTRealism

IDEAL = "ideal"
TILT: dict[str, float] = {"tilt_max_deg": 2.0, "grip_lateral_stiffness": 5000.0, "grip_angular_stiffness": 5.0}
"""The ``tilt`` set's fields (shared by ``real``); the module docstring says why these values."""


@dataclass(frozen=True)
class ConditionSet:
    """One named set of testbed conditions (a patch of the env config's realism fields)."""

    name: str
    description: str
    ft_realism: FTRealism | None = None
    """The F/T sensor's signal chain, or None for the ideal period mean."""
    domain_randomization: bool = False
    """Whether the wrist image's scene and camera are randomised per episode."""
    tilt_max_deg: float = 0.0
    """Largest peg tilt drawn per episode, degrees (``EnvConfig.tilt_max_deg``; 0: a straight peg)."""
    grip_lateral_stiffness: float | None = None
    """The grip's lateral stiffness, N/m (``SceneConfig.grip_lateral_stiffness``; None: rigid)."""
    grip_angular_stiffness: float | None = None
    """The grip's rotational stiffness, N*m/rad (``SceneConfig.grip_angular_stiffness``; None: rigid)."""
    robot: str = "cartesian"
    """What carries the hand (``SceneConfig.robot``: ``cartesian`` or ``arm6``)."""

    def apply(self, base: EnvConfig | None = None) -> EnvConfig:
        """``base`` (default ``EnvConfig()``) with this set's realism fields (sensor chain,
        randomisation, per-episode tilt, the scene's grip compliance and robot) and its name; every
        other field (the rest of the scene, outcomes, control period, ...) kept."""
        base = base or EnvConfig()
        scene = base.scene.replace(grip_lateral_stiffness=self.grip_lateral_stiffness,
                                   grip_angular_stiffness=self.grip_angular_stiffness, robot=self.robot)
        return dataclasses.replace(base, scene=scene, ft_realism=self.ft_realism,
                                   domain_randomization=self.domain_randomization,
                                   tilt_max_deg=self.tilt_max_deg, conditions=self.name)

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready dict; ``robot`` only where it is not the Cartesian default (so the sets that
        existed before it write what they always wrote)."""
        d = dataclasses.asdict(self)
        if d["robot"] == "cartesian":
            del d["robot"]
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "ConditionSet":
        """Inverse of :meth:`to_dict` (a dict without the later fields reads with their defaults);
        unknown keys raise :class:`PihError`."""
        known = {f.name for f in dataclasses.fields(cls)}
        if not isinstance(d, dict) or set(d) - known:
            raise PihError(f"invalid condition set: expected keys {sorted(known)}")
        d = dict(d)
        realism = d.pop("ft_realism", None)
        return cls(**d, ft_realism=None if realism is None else FTRealism(**realism))


CONDITIONS: dict[str, ConditionSet] = {s.name: s for s in (
    ConditionSet(IDEAL, "today's testbed: the mean wrench over each control period, a clean rendered scene"),
    ConditionSet("noise", "F/T sensor realism: low-pass, per-episode bias, drift, white noise (Robotiq FT 300-S)",
                 ft_realism=FTRealism()),
    ConditionSet("visual", "domain randomisation: table and platform colours and texture, light, distractors, "
                           "camera mount error, exposure, white balance, pixel noise", domain_randomization=True),
    ConditionSet("tilt", "the peg tilted in a compliant grip: tilt drawn per episode up to 2 degrees, "
                         "grip 5000 N/m lateral and 5 N*m/rad angular", **TILT),
    ConditionSet("arm6", "the 6-DoF arm (RV-4FL kinematics, joint servos, inverse kinematics) instead of the "
                         "Cartesian robot; ideal sensor and image", robot="arm6"),
    ConditionSet("real", "all of them: noise, visual, tilt and arm6 together", ft_realism=FTRealism(),
                 domain_randomization=True, robot="arm6", **TILT),
)}
"""The registry, by name."""


def get_conditions(name: str) -> ConditionSet:
    """The condition set called ``name``; :class:`PihError` naming the valid ones otherwise."""
    if name not in CONDITIONS:
        raise PihError(f"unknown conditions {name!r}; choose one of: {', '.join(CONDITIONS)}")
    return CONDITIONS[name]


def env_config_for(name: str, base: EnvConfig | None = None) -> EnvConfig:
    """``base`` (default ``EnvConfig()``) under the condition set ``name``."""
    return get_conditions(name).apply(base)


def pretext_env_config(name: str) -> EnvConfig | None:
    """The env the ``sim`` encoder's pretext images are rendered in for work under the set
    ``name`` (a study's pre-training, ``pih train --encoder-weights sim``): the set's own env when
    it randomises the look (``visual``, ``real``), else None, the ideal images (the other sets
    change what the F/T sensor reads or how the peg moves, not what the pretext images show, bar a
    tilted peg's lean of at most 2 degrees). A name not in :data:`CONDITIONS` gives None."""
    if name not in CONDITIONS or not CONDITIONS[name].domain_randomization:
        return None
    return env_config_for(name)


def check_collected_under(env_config: EnvConfig, name: str, what: str) -> None:
    """:class:`PihError` unless ``env_config`` (of the artefact ``what``) was made under the set
    ``name``: its recorded name and its realism fields (the set's definition applied to it changes
    nothing)."""
    wanted = get_conditions(name)
    if env_config.conditions != name:
        raise PihError(f"{what} was collected under conditions {env_config.conditions!r}, not {name!r}; "
                       f"collect it with `pih collect --conditions {name}` or leave --conditions out")
    if wanted.apply(env_config) != env_config:
        raise PihError(f"{what} is labelled {name!r} but its realism differs from the set's definition "
                       f"(collected with another version of the set?); recollect it with `pih collect --conditions {name}`")
