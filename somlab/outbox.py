"""Deliveries to a tracking server that may go away: a run keeps training while the server
is unreachable or answers 5xx, and its points and checkpoints reach the server in the order
they were made once it is back.

An :class:`Outbox` holds the deliveries not yet made, oldest first. Each new one is queued
behind them, then the outbox delivers what it can: it stops at the first that fails with an
outage (:func:`is_outage`) and tries again after a backoff (1 s, doubling to at most 60 s),
so a run is not slowed while the server is away. A newer checkpoint replaces an older one
still waiting (only the latest is worth uploading), keeping its place behind the points
logged before it. Nothing is delivered twice by the outbox; a call that the server applied
but whose answer was lost is repeated, which MLflow's metric and tag writes absorb (a point
is keyed by name, step, timestamp and value; a tag by name).

An outage longer than ``limit_s`` raises :class:`ServerAway` from the next delivery, and
:meth:`Outbox.drain` (the run's end) waits for the server up to that limit.
"""

from __future__ import annotations

import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from typing import TypeVar

T = TypeVar("T")

FIRST_RETRY_S = 1.0
MAX_RETRY_S = 60.0


class ServerAway(RuntimeError):
    """The tracking server has not taken a delivery for longer than the outbox's limit."""


def is_outage(err: BaseException) -> bool:
    """Whether ``err`` says the server could not be reached or failed (5xx), as opposed to
    refusing the request (4xx: a bug to raise, not to retry)."""
    from mlflow.exceptions import MlflowException

    if isinstance(err, ConnectionError | TimeoutError):
        return True
    if type(err).__module__.startswith(("requests", "urllib3")):
        return True
    if isinstance(err, MlflowException):
        # the client's own words for a transport failure or an error page without JSON
        if str(err).startswith("API request to"):
            return True
        return err.get_http_status_code() >= 500
    return False


def retry_outages(
    attempt: Callable[[], T],
    limit_s: float,
    clock: Callable[[], float] = time.monotonic,
    sleep: Callable[[float], None] = time.sleep,
    what: str = "the tracking server",
) -> T:
    """``attempt()``'s result, calling it again after each outage (:func:`is_outage`) with
    the outbox's backoff (1 s, doubling to at most 60 s). For a call that must succeed
    before the caller can go on, such as making a run: unlike :class:`Outbox`, it blocks.
    Any other error is raised at once. Once ``limit_s`` has passed (no wait goes beyond
    it), :class:`ServerAway` says in one line for how long ``what`` has not answered, and
    its last error."""
    start = clock()
    deadline = start + limit_s
    wait = FIRST_RETRY_S
    while True:
        try:
            return attempt()
        except Exception as err:
            if not is_outage(err):
                raise
            if clock() >= deadline:
                raise ServerAway(
                    f"{what} has not answered for {clock() - start:.0f} s "
                    f"({one_line(err)}); the limit is {limit_s:g} s (SOMLAB_SERVER_OUTAGE_S)"
                ) from None
        sleep(max(0.0, min(wait, deadline - clock())))
        wait = min(2 * wait, MAX_RETRY_S)


def one_line(err: BaseException, limit: int = 200) -> str:
    """An error's first line, at most ``limit`` characters (its type's name if empty)."""
    lines = str(err).strip().splitlines()
    text = lines[0] if lines else type(err).__name__
    return text if len(text) <= limit else text[: limit - 3] + "..."


@dataclass
class _Delivery:
    send: Callable[[], None]
    key: str | None  # deliveries with one key replace each other while they wait


class Outbox:
    """Deliveries in order, kept while the server is away (see the module docstring)."""

    def __init__(
        self,
        limit_s: float,
        clock: Callable[[], float] = time.monotonic,
        sleep: Callable[[float], None] = time.sleep,
    ) -> None:
        self.limit_s = limit_s
        self._clock = clock
        self._sleep = sleep
        self._waiting: deque[_Delivery] = deque()
        self._away_since: float | None = None
        self._next_try = 0.0
        self._backoff = FIRST_RETRY_S
        self.last_error = ""

    @property
    def waiting(self) -> int:
        """How many deliveries wait for the server."""
        return len(self._waiting)

    @property
    def away_s(self) -> float:
        """Seconds since the first failed delivery of the current outage (0 when none)."""
        return 0.0 if self._away_since is None else self._clock() - self._away_since

    def send(self, deliver: Callable[[], None], key: str | None = None) -> None:
        """Queues ``deliver`` behind the waiting ones and delivers what the server takes.
        Raises :class:`ServerAway` once an outage has lasted longer than the limit."""
        if key is not None:
            self._waiting = deque(d for d in self._waiting if d.key != key)
        self._waiting.append(_Delivery(deliver, key))
        if self._clock() >= self._next_try:
            self._deliver()
        self._check_limit()

    def drain(self) -> None:
        """Delivers everything, waiting out an outage up to the limit (then
        :class:`ServerAway`)."""
        while self._waiting:
            wait = self._next_try - self._clock()
            if wait > 0:
                self._sleep(min(wait, max(0.0, self.limit_s - self.away_s) + 0.01))
            self._deliver()
            self._check_limit()

    def _deliver(self) -> None:
        while self._waiting:
            try:
                self._waiting[0].send()
            except Exception as err:
                if not is_outage(err):
                    raise
                self.last_error = one_line(err)
                now = self._clock()
                if self._away_since is None:
                    self._away_since = now
                self._next_try = now + self._backoff
                self._backoff = min(2 * self._backoff, MAX_RETRY_S)
                return
            self._waiting.popleft()
            self._away_since = None
            self._backoff = FIRST_RETRY_S
            self._next_try = 0.0

    def _check_limit(self) -> None:
        if self._waiting and self.away_s > self.limit_s:
            raise ServerAway(
                f"the tracking server has not answered for {self.away_s:.0f} s "
                f"({self.last_error}); {len(self._waiting)} deliveries wait"
            )
