"""``somlab`` command line: one module per group of verbs, assembled by :func:`parser`.

- :mod:`~somlab.cli.training`: ``train``;
- :mod:`~somlab.cli.playing`: ``eval``, ``replay``, ``save-agents``;
- :mod:`~somlab.cli.queues`: ``reproduce``, ``study``, ``worker``;
- :mod:`~somlab.cli.figures`: ``figures``, ``export``;
- :mod:`~somlab.cli.common`: what they share (one-line errors, the parser class, options).

Bad input — an unknown game, model or field, a value out of range, a run id that does not
exist or cannot be resumed or evaluated, a corrupt checkpoint, a tracking store or Optuna
storage that cannot be opened — prints one line and exits with status 2 before any MLflow
run or Optuna trial is created. A run that fails on a NaN/inf loss prints one line and
exits with status 1 (its last good checkpoint is kept, ``--resume`` continues it). This
module holds the parser, the signal handling and :func:`main` (the ``somlab`` console
script, and ``python -m somlab.cli``).
"""

from __future__ import annotations

import argparse
import sys
from typing import Any

from somlab.cli import figures, playing, queues, training
from somlab.cli.common import Parser, fail
from somlab.outbox import ServerAway
from somlab.stop import Stopped, StopRequest, after_imports


def parser() -> argparse.ArgumentParser:
    p = Parser(
        prog="somlab",
        description="Self Other-Modeling: train and evaluate the paper's models on its games; "
        "every run is logged to MLflow (default store: $SOMLAB_HOME/mlflow.db; SOMLAB_HOME "
        "is the current folder when unset).",
    )
    sub = p.add_subparsers(dest="command", required=True, parser_class=Parser)

    training.add_parser(sub)
    playing.add_parsers(sub)
    queues.add_parsers(sub)
    figures.add_parsers(sub)
    return p


def _stop_handler(stop: StopRequest):
    """The SIGINT/SIGTERM handler: a training run stops after its current batch (so its
    resume is exact); anything else, or a second signal, stops at once. A signal during an
    import is put off until it is done (:func:`~somlab.stop.after_imports`)."""

    @after_imports
    def handle(signum: int, frame: Any) -> None:
        if not stop.request():
            raise KeyboardInterrupt(f"signal {signum}")
        print("somlab: stopping after this batch (again to stop now)", file=sys.stderr)

    return handle


def _interrupted(args: argparse.Namespace) -> str:
    """The line for an interrupt that no command turned into :class:`Stopped` (one outside
    any run: a run stopped while it exists says itself what it saved): what it leaves."""
    if args.command == "reproduce" and args.dry_run:
        return "stopped: a dry run writes nothing, and nothing was written"
    lines = {
        "train": "stopped before the run was made: nothing was trained or checkpointed",
        "eval": "stopped before the evaluation run was made: nothing was written",
        "replay": "stopped: the replays are written once all are drawn; none or only some "
        "were written, run it again",
        "save-agents": f"stopped: {getattr(args, 'out', '')} was not written",
        "reproduce": "stopped before any run started or after all finished; the runs and "
        "the queue are kept, the same command continues",
        "study": "stopped; a trial that was training is checkpointed and queued again, the "
        "same command continues the study",
        "worker": "worker stopped; a trial that was training is checkpointed and queued again",
        "export": "stopped: the export folder is as it was (a leftover .tmp folder beside it "
        "is removed by the next export)",
        "figures": "stopped: the figures and REPORT.md may be partly redrawn; run it again",
    }
    return lines.get(args.command, f"{args.command} stopped before it finished; run it again")


def main(argv: list[str] | None = None) -> int:
    import signal

    args: Any = parser().parse_args(argv)
    args.stop = StopRequest()  # the command's trainers watch it; the handler sets it
    # a command says what a stop saved (Stopped); the caller's handlers come back after
    handler = _stop_handler(args.stop)
    previous = {s: signal.signal(s, handler) for s in (signal.SIGTERM, signal.SIGINT)}
    from somlab.tracking import RunBusy, StoreError

    try:
        return args.func(args)
    except (StoreError, RunBusy) as err:  # a store that cannot be used; a run another holds
        fail(str(err))
    except ServerAway as err:  # a tracking server away for longer than the outage limit
        print(f"somlab: {err}", file=sys.stderr)
        return 1
    except Stopped as stopped:  # a stop that saved what it could says what
        print(f"somlab: {stopped}", file=sys.stderr)
        return 130
    except KeyboardInterrupt:
        print(f"somlab: {_interrupted(args)}", file=sys.stderr)
        return 130
    finally:
        for sig, old in previous.items():
            signal.signal(sig, old)
