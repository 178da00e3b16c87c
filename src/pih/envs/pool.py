"""Environments kept for reuse within one process.

Building a ``pih/PegInHole-v0`` costs about 30 ms on the 2-core VM (MJCF compile, an OpenGL
context and MuJoCo's render context, the first render); a reset of a built one costs about 2 ms.
An evaluation chunk needs one env per episode and a study's worker runs hundreds of chunks with
the same configuration, so the envs of a finished chunk wait here for the next one.

Reuse changes no result: a reset puts everything that decides an episode (the physics state, the
hole, the peg's tilt, the randomised look, the sensor chain and the random streams) back as a
function of the reset seed alone, as demonstration collection, which runs all of a worker's
episodes in one env, already relies on (``tests/test_evaluate.py`` compares records of fresh and
reused envs). Only one configuration's envs are kept at a time: taking envs of another
configuration closes the idle ones first, so the pool holds at most one chunk's worth.

Each thread has its own pool: an env that rendered holds an OpenGL context current in the thread
that made it, which EGL refuses to make current in any other (``EGL_BAD_ACCESS``), so an env built
by an evaluation in one thread is never handed to an evaluation in another.
"""

from __future__ import annotations

import json
import threading
from typing import TYPE_CHECKING, Any, Callable

if TYPE_CHECKING:
    from pih.envs.peg_in_hole import EnvConfig


class EnvPool(threading.local):
    """Idle envs of one configuration, handed out by :meth:`take` and handed back by :meth:`give`;
    per thread (a ``threading.local``: each thread sees only the envs it built)."""

    def __init__(self) -> None:
        self._key: str | None = None
        self._idle: list[Any] = []

    @staticmethod
    def key(config: "EnvConfig", render_mode: str | None) -> str:
        """What an env must match to be reused: its whole config (JSON, sorted) and render mode."""
        return json.dumps({"config": config.to_dict(), "render_mode": render_mode}, sort_keys=True)

    def take(self, config: "EnvConfig", render_mode: str | None, n: int, make: Callable[[], Any]) -> list[Any]:
        """``n`` envs of ``config``: idle ones first, the rest from ``make()``. Idle envs of another
        configuration are closed."""
        key = self.key(config, render_mode)
        if key != self._key:
            self.clear()
            self._key = key
        envs = [self._idle.pop() for _ in range(min(n, len(self._idle)))]
        return envs + [make() for _ in range(n - len(envs))]

    def give(self, config: "EnvConfig", render_mode: str | None, envs: list[Any]) -> None:
        """Keep ``envs`` (built for ``config``) for the next :meth:`take`; closed if the pool has
        moved on to another configuration meanwhile."""
        if self.key(config, render_mode) != self._key:
            for env in envs:
                env.close()
            return
        self._idle.extend(envs)

    def clear(self) -> None:
        """Close every idle env."""
        idle, self._idle, self._key = self._idle, [], None
        for env in idle:
            env.close()

    def __len__(self) -> int:
        return len(self._idle)


PROCESS_POOL = EnvPool()
"""This process's pool, one per thread (evaluation's chunks take from it)."""
