"""The outbox's rules on hand-made outages: a fake clock, and deliveries that fail the way
MLflow's client fails (its own exception types) until the 'server' comes back."""

from __future__ import annotations

import pytest
from mlflow.exceptions import MlflowException
from mlflow.protos.databricks_pb2 import (
    INTERNAL_ERROR,
    INVALID_PARAMETER_VALUE,
    RESOURCE_DOES_NOT_EXIST,
    TEMPORARILY_UNAVAILABLE,
)

from somlab.outbox import (
    FIRST_RETRY_S,
    MAX_RETRY_S,
    Outbox,
    ServerAway,
    is_outage,
    retry_outages,
)


class Server:
    """What a run delivers to: up or down, with the deliveries it took, in order."""

    def __init__(self) -> None:
        self.up = True
        self.took: list[str] = []
        self.tries = 0

    def delivery(self, name: str):
        def send() -> None:
            self.tries += 1
            if not self.up:
                raise MlflowException(
                    "API request to http://127.0.0.1:5000/api/2.0/mlflow/runs/log-batch "
                    "failed with exception HTTPConnectionPool: Max retries exceeded"
                )
            self.took.append(name)

        return send


class Clock:
    def __init__(self) -> None:
        self.now = 0.0

    def __call__(self) -> float:
        return self.now

    def sleep(self, seconds: float) -> None:
        self.now += seconds


@pytest.fixture
def setup():
    clock, server = Clock(), Server()
    return clock, server, Outbox(limit_s=300, clock=clock, sleep=clock.sleep)


def test_deliveries_wait_out_an_outage_and_arrive_in_order(setup):
    clock, server, box = setup
    box.send(server.delivery("p1"))
    server.up = False
    for i in range(2, 6):
        clock.now += 5
        box.send(server.delivery(f"p{i}"))  # training goes on: nothing raises
    assert server.took == ["p1"] and box.waiting == 4
    server.up = True
    clock.now += MAX_RETRY_S
    box.send(server.delivery("p6"))
    assert server.took == ["p1", "p2", "p3", "p4", "p5", "p6"]
    assert box.waiting == 0 and box.away_s == 0


def test_a_server_that_is_away_is_not_asked_at_every_point(setup):
    """Backoff: while it is away, a delivery is tried after 1, 2, 4, ... s, at most 60 s."""
    clock, server, box = setup
    server.up = False
    box.send(server.delivery("p0"))
    assert server.tries == 1
    for _ in range(50):  # points every 0.1 s during the first backoff: no new try
        clock.now += FIRST_RETRY_S / 100
        box.send(server.delivery("p"))
    assert server.tries == 1
    clock.now = 200.0
    box.send(server.delivery("p"))
    gaps = []
    while clock.now < 299:
        before = server.tries
        clock.now += 1
        box.send(server.delivery("p"))
        if server.tries > before:
            gaps.append(clock.now)
    assert all(b - a <= MAX_RETRY_S + 1 for a, b in zip(gaps, gaps[1:], strict=False))


def test_a_newer_checkpoint_replaces_a_waiting_one_behind_the_points_before_it(setup):
    clock, server, box = setup
    server.up = False
    box.send(server.delivery("p1"))
    box.send(server.delivery("ckpt@1"), key="checkpoint")
    box.send(server.delivery("p2"))
    box.send(server.delivery("ckpt@2"), key="checkpoint")
    server.up = True
    clock.now += MAX_RETRY_S
    box.drain()
    assert server.took == ["p1", "p2", "ckpt@2"]


def test_an_outage_past_the_limit_raises_server_away_and_keeps_the_deliveries(setup):
    clock, server, box = setup
    server.up = False
    box.send(server.delivery("p1"))
    clock.now += 299
    box.send(server.delivery("p2"))
    clock.now += 2
    with pytest.raises(ServerAway, match="has not answered for 301 s"):
        box.send(server.delivery("p3"))
    assert box.waiting == 3 and server.took == []


def test_drain_waits_for_the_server_up_to_the_limit(setup):
    clock, server, box = setup
    server.up = False
    box.send(server.delivery("p1"))
    with pytest.raises(ServerAway):
        box.drain()
    assert 300 < clock.now < 302  # waited out the limit, not longer
    server.up = True
    box.drain()  # once it is back the points go, late but all
    assert server.took == ["p1"]


def test_a_refused_request_is_a_bug_not_an_outage(setup):
    _, _, box = setup

    def refused() -> None:
        raise MlflowException("bad metric", error_code=INVALID_PARAMETER_VALUE)

    with pytest.raises(MlflowException, match="bad metric"):
        box.send(refused)


class Flaky:
    """A call that fails with an outage ``down`` times, then answers; records its calls'
    times."""

    def __init__(self, clock: Clock, down: int, answer: str = "made") -> None:
        self.clock, self.down, self.answer = clock, down, answer
        self.at: list[float] = []

    def __call__(self) -> str:
        self.at.append(self.clock.now)
        if len(self.at) <= self.down:
            raise ConnectionResetError(104, "Connection reset by peer")
        return self.answer


def test_retry_outages_waits_with_the_outbox_backoff_until_the_call_answers():
    clock = Clock()
    call = Flaky(clock, down=8)
    assert retry_outages(call, limit_s=1000, clock=clock, sleep=clock.sleep) == "made"
    waits = [b - a for a, b in zip(call.at, call.at[1:], strict=False)]
    assert len(call.at) == 9
    assert waits == [1.0, 2.0, 4.0, 8.0, 16.0, 32.0, 60.0, 60.0]  # doubling, at most 60 s
    assert (waits[0], waits[-1]) == (FIRST_RETRY_S, MAX_RETRY_S)


def test_retry_outages_gives_up_with_the_outage_after_its_limit():
    clock = Clock()
    call = Flaky(clock, down=10**6)
    with pytest.raises(ServerAway, match=r"has not answered for 300 s \(\[Errno 104\] Conn"):
        retry_outages(call, limit_s=300, clock=clock, sleep=clock.sleep)
    assert call.at[-1] == 300  # no wait goes past the limit; the last try is at it


def test_retry_outages_raises_a_refusal_at_once():
    clock = Clock()
    tries = []

    def refused() -> None:
        tries.append(clock.now)
        raise MlflowException("bad", error_code=INVALID_PARAMETER_VALUE)

    with pytest.raises(MlflowException, match="bad"):
        retry_outages(refused, limit_s=300, clock=clock, sleep=clock.sleep)
    assert tries == [0.0]


@pytest.mark.parametrize(
    ("err", "outage"),
    [
        (ConnectionRefusedError(), True),
        (TimeoutError(), True),
        (MlflowException("API request to http://h/api failed with exception ..."), True),
        (MlflowException("boom", error_code=INTERNAL_ERROR), True),
        (MlflowException("busy", error_code=TEMPORARILY_UNAVAILABLE), True),
        (MlflowException("no such run", error_code=RESOURCE_DOES_NOT_EXIST), False),
        (MlflowException("bad", error_code=INVALID_PARAMETER_VALUE), False),
        (ValueError("a bug"), False),
    ],
)
def test_what_counts_as_an_outage(err, outage):
    assert is_outage(err) == outage
