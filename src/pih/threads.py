"""How many threads each kind of work gets (one place for the project's thread policy).

- Small networks (frozen-encoder training, rollouts in parallel workers): one torch thread; on a
  2-core machine with anything else running, 2 threads made small MLPs 5-40x slower.
- Large convolutions (feature extraction, a deployed policy waiting in a control loop): every
  core this process may run on (:func:`available_cores`).
"""

from __future__ import annotations

import contextlib
import os
from typing import Iterator


def available_cores() -> int:
    """The cores this process may run on (its CPU affinity where the OS has one), at least 1."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # not Linux
        return max(1, os.cpu_count() or 1)


@contextlib.contextmanager
def torch_threads(n: int | None) -> Iterator[None]:
    """Run the block with ``n`` torch intra-op threads (None: leave them as they are), then restore."""
    if n is None:
        yield
        return
    import torch

    saved = torch.get_num_threads()
    torch.set_num_threads(n)
    try:
        yield
    finally:
        torch.set_num_threads(saved)
