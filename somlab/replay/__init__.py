"""Episode replays: a trained run's evaluation episodes as an animated GIF and an HTML page.

:func:`write_replays` (``somlab replay``, ``somlab eval --replays``) plays and records the
episodes (:mod:`~somlab.replay.record`), draws each step as a frame, the grid and each
agent's belief about the other (:mod:`~somlab.replay.frames`), writes each episode as a GIF
and an HTML page (:mod:`~somlab.replay.files`), and logs them to the run under
``replays/``.
"""

from __future__ import annotations

import shutil
import tempfile
from pathlib import Path

from somlab import tracking
from somlab.evaluate import eval_seed
from somlab.replay.files import FORMATS, write_episode
from somlab.replay.record import record_episodes

ARTIFACT_DIR = "replays"


def default_folder(run_id: str) -> Path:
    """``$SOMLAB_HOME/replays/<run_id>/``."""
    return tracking.project_root() / ARTIFACT_DIR / run_id


def write_replays(
    loaded: tracking.LoadedRun,
    episodes: int,
    seed: int | None = None,
    formats: tuple[str, ...] = FORMATS,
    out: Path | None = None,
    log_to: str | None = None,
    batch_width: int | None = None,
    log: bool = True,
) -> tuple[Path, list[Path]]:
    """Records ``episodes`` of ``loaded``'s run (seed default: the run's seed + 10000, as
    ``somlab eval``), writes them into ``out`` (default :func:`default_folder` of ``log_to``)
    and logs them to the MLflow run ``log_to`` (default the trained run) under ``replays/``.
    ``log=False`` logs nothing (agents from a file, no store).
    Everything is drawn in a temporary folder first, so a failure leaves ``out`` as it was.
    Returns the folder and the files."""
    config = loaded.config
    seed = eval_seed(config, seed)
    log_to = log_to or loaded.run_id
    out = Path(out) if out is not None else default_folder(log_to)
    recorded = record_episodes(config, loaded.agents, episodes, seed, batch_width)
    with tempfile.TemporaryDirectory() as tmp:
        names = [p.name for ep in recorded for p in write_episode(ep, Path(tmp), formats)]
        if log:
            tracking.log_artifacts(log_to, Path(tmp), ARTIFACT_DIR)
        out.mkdir(parents=True, exist_ok=True)
        for name in names:
            shutil.copyfile(Path(tmp) / name, out / name)
    return out, [out / name for name in names]
