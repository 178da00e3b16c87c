"""The wrist force/torque sensor.

MuJoCo's ``force``/``torque`` sensors on ``ft_site`` measure the wrench between the peg body and
the end-effector body it is welded to (with a tilted peg or a compliant grip, between the gripper
body that carries the site and the hand: the wrench the hand transmits to gripper and peg). Reading convention (checked by the tests): the wrench the
flange exerts on the peg, in the sensor frame, whose axes are parallel to the base frame (the
Cartesian robot's end effector does not rotate; on the 6-DoF arm, :mod:`pih.sim.arm6`, they turn
with the tool, which tilts under contact by up to about 0.75 degrees at the 50 N stop, so about
1 % of a reading lands on the other axes); torque about the flange point. At rest in free air it reads
``(0, 0, +m g)`` (the peg's weight, as an untared real sensor would); pressing the peg down onto
the platform with N newtons lowers ``fz`` by N.

A reading is ``clip(wrench + bias + noise, -range, +range)``: Gaussian noise and a constant bias
(MuJoCo's own sensor ``noise`` attribute is not applied in simulation, so they are added here),
then saturation at the sensor's rated range, as a real sensor's electronics saturate. The range
also bounds the environment's observation space.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import mujoco
import numpy as np

from pih.errors import PihError
from pih.sim.scene import NAMES

FORCE_RANGE = 200.0
"""Rated force range per axis, N (the order of the paper's 1F-FS001-W200 sensor); readings saturate here."""
TORQUE_RANGE = 10.0
"""Rated torque range per axis, N*m; readings saturate here."""
RANGE = np.array([FORCE_RANGE] * 3 + [TORQUE_RANGE] * 3)
"""Saturation limits of ``(fx, fy, fz, tx, ty, tz)``, (6,) N and N*m."""
_LOW = -RANGE


@dataclass(frozen=True)
class FTNoise:
    """Gaussian noise and constant bias of the F/T sensor (N for forces, N*m for torques)."""

    force_std: float = 0.0
    torque_std: float = 0.0
    force_bias: tuple[float, float, float] = (0.0, 0.0, 0.0)
    torque_bias: tuple[float, float, float] = (0.0, 0.0, 0.0)

    def __post_init__(self) -> None:
        stds = (self.force_std, self.torque_std)
        if not all(math.isfinite(s) and s >= 0 for s in stds):
            raise PihError("invalid sensor setting: noise standard deviations must be finite and >= 0")
        for name, bias in (("force_bias", self.force_bias), ("torque_bias", self.torque_bias)):
            b = np.asarray(bias, dtype=float)
            if b.shape != (3,) or not np.all(np.isfinite(b)):
                raise PihError(f"invalid sensor setting: {name} must be three finite numbers")


class ForceTorqueSensor:
    """Reads the 6-axis wrench ``(fx, fy, fz, tx, ty, tz)``, float64 (6,), N and N*m, sensor frame."""

    def __init__(self, model: mujoco.MjModel, noise: FTNoise = FTNoise()) -> None:
        f, t = model.sensor(NAMES.force_sensor), model.sensor(NAMES.torque_sensor)
        fa, ta = int(model.sensor_adr[f.id]), int(model.sensor_adr[t.id])
        self._force = slice(fa, fa + 3)
        self._torque = slice(ta, ta + 3)
        self._noise = noise
        self._bias = np.array([*noise.force_bias, *noise.torque_bias], dtype=float)
        self._std = np.array([noise.force_std] * 3 + [noise.torque_std] * 3)
        self._noisy = bool(self._std.any())

    def true_wrench(self, data: mujoco.MjData) -> np.ndarray:
        """The noiseless, unsaturated wrench (6,), N and N*m, at the last computed state."""
        return np.concatenate([data.sensordata[self._force], data.sensordata[self._torque]])

    def measure(self, wrench: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """What the sensor reports for a true ``wrench`` (6,) (fx, fy, fz N; tx, ty, tz N*m, sensor
        frame, axes parallel to the base frame): bias, noise drawn from ``rng`` (no draw when the
        noise is off), then saturation at :data:`RANGE`; the reading (6,) in the same units and frame."""
        reading = wrench + self._bias
        if self._noisy:
            reading = reading + rng.normal(0.0, 1.0, 6) * self._std
        return np.minimum(np.maximum(reading, _LOW), RANGE)  # np.clip's bits without its Python wrapper

    def read(self, data: mujoco.MjData, rng: np.random.Generator) -> np.ndarray:
        """The reading (6,) of the wrench at the last computed state (see :meth:`measure`)."""
        return self.measure(self.true_wrench(data), rng)
