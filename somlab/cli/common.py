"""What the verbs of the command line share: one-line errors, the parser, options, progress.

Bad input prints one line, ``somlab: error: ...``, and exits with status 2 (:func:`fail`),
argparse's usage errors included (:class:`Parser`). The options that several verbs take
(``--set``, a played run and its episodes, a queue's storage and workers, a database
storage's heartbeat) are added here, so that each says the same thing wherever it appears.
A verb is made by :func:`verb` from its ``cmd_*`` function, whose docstring is its ``--help``.
"""

from __future__ import annotations

import argparse
import inspect
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any, NoReturn

from somlab.config import BACKEND_NAMES

EXIT_USAGE = 2


def fail(message: str) -> NoReturn:
    print(f"somlab: error: {message}", file=sys.stderr)
    raise SystemExit(EXIT_USAGE)


class Parser(argparse.ArgumentParser):
    """argparse, but a usage error is one line and exit status 2, like every other error."""

    def error(self, message: str) -> None:  # type: ignore[override]
        fail(f"{message} (see {self.prog} --help)")


class Progress:
    """A tqdm bar drawn on first use, when the run has started: an error found before
    then is the only line on stderr, with no empty bar above it."""

    def __init__(self, desc: str) -> None:
        self.desc = desc
        self.bar: Any = None

    def __getattr__(self, name: str) -> Any:
        if self.bar is None:
            from tqdm.auto import tqdm

            self.bar = tqdm(
                desc=self.desc, unit="ep", unit_scale=True, dynamic_ncols=True, disable=None
            )
        return getattr(self.bar, name)

    def __enter__(self) -> Progress:
        return self

    def __exit__(self, *exc: Any) -> None:
        if self.bar is not None:
            self.bar.close()


def check_storage(url: str | None) -> None:
    """A storage option that cannot work fails here, before anything is written: a journal
    path whose folder is missing or that is a folder, a URL of another kind, or one
    SQLAlchemy cannot build an engine for (malformed, no driver). Connecting is left to
    the command (a server that is down is not bad input)."""
    if not url:
        return
    if "://" not in url:
        path = Path(url)
        if path.is_dir() or not path.absolute().parent.is_dir():
            fail(f"--storage {url!r}: a journal file path must be a file in an existing folder")
        return
    if not url.split("://", 1)[0].startswith(("postgresql", "mysql", "sqlite")):
        fail(
            f"--storage must be a journal file path or a postgresql:// / mysql:// URL, got {url!r}"
        )
    import sqlalchemy

    try:
        sqlalchemy.create_engine(url).dispose()
    except Exception as err:  # ArgumentError, NoSuchModuleError, ImportError, ValueError
        from somlab.tracking import first_line

        fail(f"--storage {url!r} is not a usable database URL ({first_line(err)})")


def verb(sub: Any, func: Callable[[argparse.Namespace], int], help: str) -> Parser:
    """The subcommand that runs ``func``, named after it (``cmd_save_agents``: ``save-agents``).
    Its ``--help`` description is ``func``'s docstring, so that what a verb does is written
    once, at its code."""
    name = func.__name__.removeprefix("cmd_").replace("_", "-")
    p = sub.add_parser(name, help=help, description=inspect.cleandoc(func.__doc__ or ""))
    p.set_defaults(func=func)
    return p


def set_option(p: argparse.ArgumentParser, what: str) -> None:
    p.add_argument(
        "--set", action="append", default=[], metavar="FIELD=VALUE", help=f"{what} (repeatable)"
    )


def played_run_options(p: argparse.ArgumentParser, episodes: int, what: str) -> None:
    """A trained run and the episodes it plays without learning (eval, replay)."""
    p.add_argument(
        "run_id", help="MLflow run id of a training run, or a file from somlab save-agents"
    )
    p.add_argument("--episodes", type=int, default=episodes, help=f"{what} (default {episodes})")
    seed_help = "evaluation seed (default: the run's seed + 10000)"
    p.add_argument("--seed", type=int, default=None, help=seed_help)
    p.add_argument(
        "--backend",
        choices=BACKEND_NAMES,
        default=None,
        help="which backend plays the episodes (default: the run's train.backend); both give "
        "the same numbers from the same seed",
    )


def queue_options(p: argparse.ArgumentParser, jobs: str) -> None:
    """``--storage`` of a queue and, where the command queues ``jobs``, ``--workers``."""
    if jobs:
        workers_help = (
            f"worker processes on this machine (0: only queue the {jobs}, for somlab worker)"
        )
        p.add_argument("--workers", type=int, default=1, help=workers_help)
    storage_help = (
        "the queue's Optuna storage: a journal file (default $SOMLAB_HOME/optuna.journal) or a "
        "postgresql:// URL shared by several machines"
    )
    p.add_argument("--storage", default=None, help=storage_help)


def heartbeat_options(p: argparse.ArgumentParser) -> None:
    """``--heartbeat`` and ``--grace``: how a database storage finds a dead worker."""
    p.add_argument(
        "--heartbeat",
        type=int,
        default=60,
        metavar="S",
        help="database storage: seconds between a running trial's heartbeats (default 60)",
    )
    p.add_argument(
        "--grace",
        type=int,
        default=180,
        metavar="S",
        help="database storage: a trial silent this long is failed and retried, "
        "continuing its MLflow run (default 180)",
    )
