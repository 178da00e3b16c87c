"""A function run in a thread for the length of a block: a test holds a real run (a training, a
DAgger loop) at a point of its choosing, acts beside it, then lets it finish."""

from __future__ import annotations

import contextlib
import threading
from typing import Callable, Iterator


@contextlib.contextmanager
def in_background(run: Callable[[], object], release: threading.Event, timeout: float = 120.0) -> Iterator[None]:
    """Start ``run()`` in a thread; at the end of the block set ``release`` (the event ``run``
    waits on), join the thread and re-raise what ``run`` raised, so a first run that broke fails
    the test."""
    failed: list[BaseException] = []

    def target() -> None:
        try:
            run()
        except BaseException as exc:  # noqa: BLE001 - re-raised in the test's thread
            failed.append(exc)

    thread = threading.Thread(target=target)
    thread.start()
    try:
        yield
    finally:
        release.set()
        thread.join(timeout)
    assert not thread.is_alive(), "the background run did not finish"
    if failed:
        raise failed[0]
