"""A protective-stop window's substeps in one MuJoCo call, its per-substep readings from the sensor history.

The environment's protective stop and F/T filter need, for every physics substep of a window,
the wrench at the F/T site and whether anything touches (``data.ncon > 0``). Read in Python after
each ``mj_step``, that costs a Python-level call and two reads per substep (about 0.1 ms of a
control period's 50 substeps). MuJoCo keeps the last ``nsample`` readings of a sensor in
``data.history`` when the sensor has ``nsample`` set, inserting one per ``mj_step`` after the
step's sensors are computed, so one ``mj_step(nstep=n)`` per window gives the same numbers:

- the ``force`` and ``torque`` sensors on the F/T site get ``nsample`` (their ``sensordata`` is
  unchanged: no ``delay``, no ``interval``);
- a ``contact`` sensor with no matching criteria (it matches every contact), ``data="found"``,
  ``num=1``, reads the number of contacts of each substep's collision, which is ``data.ncon``.

Sensors do not act on the physics, so a model with the history integrates bit for bit like one
without it (``tests/test_windows.py`` holds every substep's wrench, contact flag and state to the
per-substep loop).

History buffer layout (MuJoCo 3.3+), at ``model.sensor_historyadr[i]`` in ``data.history``:
``[user, cursor, times (nsample,), values (nsample, dim)]``, a ring whose newest sample is at
``cursor``; after ``mj_resetData`` the cursor is ``nsample - 1``. The environment gives the ring
a whole control period (``nsample`` = its substeps), so each period that is not cut short starts
on the ring's first slot and its substeps lie in time order, read as views.
"""

from __future__ import annotations

import mujoco
import numpy as np

from pih.sim.scene import NAMES

CONTACT_SENSOR = "window_contact"
"""Name of the added contact sensor (``found``: how many contacts the substep's collision found)."""


def add_window_history(spec: mujoco.MjSpec, nsample: int) -> None:
    """Give ``spec``'s F/T force and torque sensors a history of ``nsample`` substeps and add the
    :data:`CONTACT_SENSOR` with the same history (appended last, so the F/T sensors keep their
    ``sensordata`` addresses)."""
    if nsample < 1:
        raise ValueError(f"nsample must be >= 1, got {nsample}")
    names = {NAMES.force_sensor, NAMES.torque_sensor}
    found = 0
    for sensor in spec.sensors:
        if sensor.name in names:
            sensor.nsample = nsample
            found += 1
    if found != len(names):
        raise ValueError(f"the scene has no F/T sensors {sorted(names)}")
    spec.add_sensor(name=CONTACT_SENSOR, type=mujoco.mjtSensor.mjSENS_CONTACT,
                    intprm=[1 << int(mujoco.mjtConDataField.mjCONDATA_FOUND), 0, 1], nsample=nsample)


class PeriodHistory:
    """A control period's per-substep readings, read back from ``data.history`` after its windows are stepped.

    ``model`` must have been built with :func:`add_window_history` with ``nsample`` equal to the
    period's substeps. Call :meth:`begin` before the period's first ``mj_step``; then, after the
    substeps up to ``stop`` have run, :meth:`mean_force` and :meth:`contact` read any window
    ``[start, stop)`` of them (substep indices within the period) and :meth:`wrenches` the whole.
    A period that starts on a ring slot other than the first (after a period cut short by the
    protective stop) is read through index arrays instead of views. The reader keeps views into
    ``data.history``, so it belongs to that one ``data``.
    """

    def __init__(self, model: mujoco.MjModel, data: mujoco.MjData) -> None:
        try:
            ids = [model.sensor(name).id for name in (NAMES.force_sensor, NAMES.torque_sensor, CONTACT_SENSOR)]
        except KeyError:
            ids = []
        sizes = {int(model.sensor_history[i, 0]) for i in ids}
        if len(sizes) != 1 or 0 in sizes:
            raise ValueError("the model has no window history: build it with history > 0 (add_window_history)")
        self.nsample = n = sizes.pop()
        """Substeps the rings hold: the longest period they can return."""
        history = data.history
        self._history = history
        self._cursor = int(model.sensor_historyadr[ids[0]]) + 1  # the three rings advance together
        starts = [int(model.sensor_historyadr[i]) + 2 + n for i in ids]
        self._force = history[starts[0]:starts[0] + 3 * n].reshape(n, 3)
        self._torque = history[starts[1]:starts[1] + 3 * n].reshape(n, 3)
        self._contact = history[starts[2]:starts[2] + n]
        self._base = 0

    def begin(self) -> None:
        """Note the ring slot the period's first substep will be written to."""
        self._base = (int(self._history[self._cursor]) + 1) % self.nsample

    def _rows(self, start: int, stop: int) -> slice | np.ndarray:
        if not 0 <= start < stop <= self.nsample:
            raise ValueError(f"a window lies within the period's {self.nsample} substeps, got [{start}, {stop})")
        if self._base == 0:
            return slice(start, stop)
        return (self._base + np.arange(start, stop)) % self.nsample

    def mean_force(self, start: int, stop: int) -> tuple[float, float, float]:
        """The mean true force ``(fx, fy, fz)`` over substeps ``[start, stop)``, N, sensor frame.

        Summed row by row in time order, then divided by the count: the bits of numpy's
        ``force.sum(axis=0) / n`` (a reduction over the outer axis accumulates row by row), in
        Python floats, because the numpy calls cost 2 to 3 times their warm time after a window of
        physics has evicted them from the caches."""
        rows = self._force[self._rows(start, stop)].tolist()
        fx, fy, fz = rows[0]
        for x, y, z in rows[1:]:
            fx += x
            fy += y
            fz += z
        n = stop - start
        return fx / n, fy / n, fz / n

    def contact(self, start: int, stop: int) -> bool:
        """Whether any of substeps ``[start, stop)`` had a contact (``data.ncon > 0``)."""
        return any(self._contact[self._rows(start, stop)].tolist())

    def wrenches(self, stop: int, out: np.ndarray) -> np.ndarray:
        """Write substeps ``[0, stop)``'s true wrenches ``(fx, fy, fz, tx, ty, tz)`` into
        ``out[:stop]`` (N and N*m, sensor frame, oldest first) and return that (stop, 6) view."""
        rows = self._rows(0, stop)
        out[:stop, :3] = self._force[rows]
        out[:stop, 3:] = self._torque[rows]
        return out[:stop]
