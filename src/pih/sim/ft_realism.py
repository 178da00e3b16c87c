"""A real F/T sensor's signal chain: electronics low-pass, per-episode bias, drift, white noise.

The ideal testbed observes the mean true wrench over each control period (see
:mod:`pih.envs.peg_in_hole`). With :class:`FTRealism` set (``EnvConfig.ft_realism``, the ``noise``
condition set) the observation instead is what a real sensor's output gives when sampled once per
control period::

    reading_k = lowpass(wrench)(t_k) + bias + drift(t_k) + white_k

- ``lowpass``: a first-order filter (the electronics' anti-aliasing filter), cut-off
  ``cutoff_hz``, time constant ``tau = 1 / (2 pi cutoff_hz)``, integrated exactly over every
  physics substep of the period (zero-order hold of the substep wrench); its state starts at the
  wrench at rest on reset, as a sensor that has been on for a while.
- ``bias``: the zero offset left after taring, drawn once per episode, ``N(0, bias_std)`` per axis.
- ``drift``: a random walk from zero at reset, increments ``N(0, drift^2 dt)`` per axis and control
  period ``dt`` (``drift`` in N/sqrt(s) and N*m/sqrt(s)), so its variance grows as ``drift^2 t``.
- ``white``: the output noise, ``N(0, noise_std)`` per axis and sample, independent.

Axes ``(fx, fy, fz, tx, ty, tz)``, N and N*m, sensor frame. Saturation at the sensor's range and
the older :class:`pih.sim.sensors.FTNoise` come after this chain, in
:meth:`pih.sim.sensors.ForceTorqueSensor.measure`.

Defaults: the white noise is the Robotiq FT 300-S datasheet's "signal noise" (0.1 N on Fx, Fy, Fz;
0.005 N*m on Mx, My; 0.003 N*m on Mz), a sensor of the paper's class (a 6-axis wrist sensor for
a cobot; the paper's own 1F-FS001-W200 publishes no noise figures). That datasheet states no
drift rate, residual offset or filter, so those defaults are ours, stated as assumptions: a
residual bias of twice the noise (a tare with the cable pulled differently), a drift of 0.02 N/sqrt(s)
and 0.001 N*m/sqrt(s) (about 0.05 N over a 7.5 s episode), and a 10 Hz cut-off (the Nyquist
frequency of the 20 Hz observation, where an anti-aliasing filter belongs).
"""

from __future__ import annotations

import math
import numbers
from dataclasses import dataclass

import numpy as np

from pih.errors import PihError

DATASHEET = "Robotiq FT 300-S"
"""The sensor whose datasheet gives :class:`FTRealism`'s default white noise."""


def _axes(force: float, torque_xy: float, torque_z: float) -> tuple[float, ...]:
    return (force, force, force, torque_xy, torque_xy, torque_z)


@dataclass(frozen=True)
class FTRealism:
    """Settings of the sensor's signal chain (see the module docstring), each (6,) per axis
    ``(fx, fy, fz, tx, ty, tz)`` in N and N*m."""

    noise_std: tuple[float, float, float, float, float, float] = _axes(0.1, 0.005, 0.003)
    """White output noise per sample, N and N*m (the Robotiq FT 300-S datasheet's signal noise)."""
    bias_std: tuple[float, float, float, float, float, float] = _axes(0.2, 0.01, 0.006)
    """Spread of the per-episode zero offset, N and N*m (assumed: twice the noise)."""
    drift: tuple[float, float, float, float, float, float] = _axes(0.02, 0.001, 0.001)
    """Random-walk drift, N/sqrt(s) and N*m/sqrt(s) (assumed)."""
    cutoff_hz: float = 10.0
    """Cut-off of the first-order low-pass, Hz (assumed: the 20 Hz observation's Nyquist frequency)."""

    def __post_init__(self) -> None:
        for name in ("noise_std", "bias_std", "drift"):
            value = getattr(self, name)
            ok = isinstance(value, (tuple, list)) and len(value) == 6 and all(
                isinstance(v, numbers.Real) and not isinstance(v, bool) and math.isfinite(v) and v >= 0 for v in value)
            if not ok:
                raise PihError(f"invalid sensor setting: ft_realism.{name} must be six finite numbers >= 0")
            object.__setattr__(self, name, tuple(float(v) for v in value))
        c = self.cutoff_hz
        if not (isinstance(c, numbers.Real) and not isinstance(c, bool) and math.isfinite(c) and c > 0):
            raise PihError(f"invalid sensor setting: ft_realism.cutoff_hz must be a positive number, got {c!r}")

    @property
    def time_constant(self) -> float:
        """The low-pass filter's time constant, s."""
        return 1.0 / (2 * math.pi * self.cutoff_hz)


class FTSignalChain:
    """The per-episode state of :class:`FTRealism`'s chain: filter output, bias and drift, and the
    episode's own random stream (so the chain never draws from the env's ``np_random``)."""

    def __init__(self, settings: FTRealism, substep: float) -> None:
        """``substep``: the physics timestep, s (the filter's integration step)."""
        self.settings = settings
        self._decay = math.exp(-substep / settings.time_constant)
        self._noise = np.array(settings.noise_std)
        self._bias_std = np.array(settings.bias_std)
        self._drift_rate = np.array(settings.drift)
        self._weights: dict[int, np.ndarray] = {}
        self._filtered = np.zeros(6)
        self._bias = np.zeros(6)
        self._drift = np.zeros(6)
        self._rng = np.random.default_rng(0)

    def reset(self, rest: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """Start an episode at the true wrench ``rest`` (6,): the filter settled there, a new bias
        drawn from ``rng`` (kept for the episode's later draws), no drift yet. Returns the reading."""
        self._rng = rng
        self._filtered = np.array(rest, dtype=float)
        self._bias = rng.normal(0.0, 1.0, 6) * self._bias_std
        self._drift = np.zeros(6)
        return self._reading()

    def step(self, wrenches: np.ndarray, period: float) -> np.ndarray:
        """Advance by one control period of ``period`` s whose substeps' true wrenches are
        ``wrenches`` (n, 6), oldest first; returns the reading (6,) sampled at its end."""
        n = len(wrenches)
        weights = self._weights.get(n)
        if weights is None:  # y_n = d^n y_0 + sum_i (1 - d) d^(n-1-i) x_i, exact for a held input
            weights = (1 - self._decay) * self._decay ** np.arange(n - 1, -1, -1)
            self._weights[n] = weights
        self._filtered = self._decay ** n * self._filtered + weights @ wrenches
        self._drift = self._drift + self._rng.normal(0.0, 1.0, 6) * self._drift_rate * math.sqrt(period)
        return self._reading()

    def _reading(self) -> np.ndarray:
        return self._filtered + self._bias + self._drift + self._rng.normal(0.0, 1.0, 6) * self._noise
