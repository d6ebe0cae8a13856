"""A request to stop training on a batch boundary, from whoever asks (the CLI's SIGINT and
SIGTERM handler) to the trainers that honour it (:class:`somlab.train.Trainer`).

Stopping after the current batch makes the checkpoint written then exactly one a periodic
checkpoint could have been, so the resumed run is bitwise the uninterrupted one. The CLI
makes one :class:`StopRequest` per command and passes it down (``cli`` -> ``runs`` ->
``Trainer``); nothing about stopping is held at module level.
"""

from __future__ import annotations

import os
import threading
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from types import FrameType
from typing import Any

Handler = Callable[[int, Any], None]

#: seconds after which a signal that arrived during an import is delivered again
IMPORT_RETRY_S = 0.1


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


def _importing(frame: FrameType | None) -> bool:
    """Whether the interrupted code is inside an ``import`` (importlib's ``_find_and_load``
    is on its stack)."""
    while frame is not None:
        code = frame.f_code
        if code.co_name == "_find_and_load" and code.co_filename.startswith("<frozen importlib"):
            return True
        frame = frame.f_back
    return False


def after_imports(handler: Handler) -> Handler:
    """``handler``, put off while the main thread is importing a module.

    torch's native initialisation calls back into Python while ``import torch`` runs; an
    exception a signal handler raises there cannot cross the C++ frames, and the process
    aborts (SIGABRT, "terminate called after throwing an instance of
    'pybind11::error_already_set'") instead of stopping cleanly. So a signal that arrives
    during an import is sent again every :data:`IMPORT_RETRY_S` seconds until the import is
    done; the handler then sees it once, as if it had arrived then.
    """

    def deferring(signum: int, frame: Any) -> None:
        if _importing(frame):
            again = threading.Timer(IMPORT_RETRY_S, os.kill, (os.getpid(), signum))
            again.daemon = True
            again.start()
            return
        handler(signum, frame)

    return deferring


class Stopped(KeyboardInterrupt):
    """A command stopped by a signal that has saved what it could: its message is the one
    line the CLI prints (what was saved, and how to continue)."""
