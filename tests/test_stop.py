"""Stopping a run on a batch boundary: the StopRequest the CLI's signal handler sets and the
trainer watches (tests/test_reliability.py and tests/test_resume_kill.py send real signals)."""

from __future__ import annotations

import signal

import pytest

from somlab.cli import _stop_handler
from somlab.stop import StopRequest
from somlab.train import Trainer
from tests.test_train import tiny


def test_a_request_is_taken_only_while_a_trainer_watches_and_only_once():
    stop = StopRequest()
    assert not stop.request()  # nobody is training: the caller stops at once
    assert not stop.is_set()
    with stop.watching():
        assert stop.request()
        assert stop.is_set()
        assert not stop.request()  # a second request: stop at once
    stop.clear()
    assert not stop.is_set()


def test_the_trainer_stops_after_the_batch_in_which_the_stop_was_asked():
    stop = StopRequest()
    saved = []

    def log(metrics, step):
        if step == 8:
            assert stop.request()

    trainer = Trainer(tiny(episodes=32), log=log, checkpoint=saved.append, stop=stop)
    with pytest.raises(KeyboardInterrupt):
        trainer.run()
    assert trainer.episodes_done["train"] == 8  # the batch boundary the caller checkpoints
    assert not stop.request()  # no trainer watches any more


def test_the_handler_stops_at_once_unless_a_trainer_runs_and_then_on_the_second_signal(capsys):
    stop = StopRequest()
    handle = _stop_handler(stop)
    with pytest.raises(KeyboardInterrupt):
        handle(signal.SIGTERM, None)
    with stop.watching():
        handle(signal.SIGINT, None)
        assert "stopping after this batch" in capsys.readouterr().err
        with pytest.raises(KeyboardInterrupt):
            handle(signal.SIGINT, None)
