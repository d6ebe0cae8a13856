"""A request to stop training on a batch boundary, from whoever asks (the CLI's SIGINT and
SIGTERM handler) to the trainers that honour it (:class:`somlab.train.Trainer`).

Stopping after the current batch makes the checkpoint written then exactly one a periodic
checkpoint could have been, so the resumed run is bitwise the uninterrupted one. The CLI
makes one :class:`StopRequest` per command and passes it down (``cli`` -> ``runs`` ->
``Trainer``); nothing about stopping is held at module level.
"""

from __future__ import annotations

import threading
from collections.abc import Iterator
from contextlib import contextmanager


class StopRequest:
    """An event that trainers watch while they run (:meth:`watching`) and check between
    batches (:meth:`is_set`). :meth:`request` sets it only while a trainer watches and only
    once, so that the asker knows when to stop at once instead.

    A signal handler runs in the main thread between two bytecodes, so the count of
    watchers takes no lock (the handler could interrupt the holder of one).
    """

    def __init__(self) -> None:
        self._event = threading.Event()
        self._watchers = 0

    def request(self) -> bool:
        """Asks the running trainers to stop after their current batch. Returns False when
        none is running, or a stop was asked already: the caller should stop at once."""
        if not self._watchers or self._event.is_set():
            return False
        self._event.set()
        return True

    def set(self) -> None:
        """Asks any trainer, running now or started later, to stop after its current batch
        (a queue worker between two jobs: the next one stops after its first batch)."""
        self._event.set()

    def is_set(self) -> bool:
        """Whether a stop was asked (the trainer checks this after each batch)."""
        return self._event.is_set()

    def clear(self) -> None:
        self._event.clear()

    @contextmanager
    def watching(self) -> Iterator[StopRequest]:
        """Marks a trainer as running for the duration of the block."""
        self._watchers += 1
        try:
            yield self
        finally:
            self._watchers -= 1


class Stopped(KeyboardInterrupt):
    """A command stopped by a signal that has saved what it could: its message is the one
    line the CLI prints (what was saved, and how to continue)."""
