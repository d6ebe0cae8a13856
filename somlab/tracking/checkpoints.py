"""A run's config and checkpoint artifacts: written atomically, read back and checked.

A checkpoint (``checkpoints/latest.pt``) is saved so that its path always holds a complete
one (:func:`save_atomically`: a crash or a full disk leaves the previous one), and read back
with ``weights_only=True``, checked to be a whole somlab checkpoint of its own run, before
its networks are built (:func:`load_run`). torch is imported only here, where a checkpoint
is written or read: processes that only log or read runs (analysis, many workers starting
at once) skip its import time.
"""

from __future__ import annotations

import errno
import io
import json
import os
import shutil
import tempfile
import uuid
from dataclasses import dataclass
from pathlib import Path
from typing import Any
from urllib.parse import unquote, urlparse

import mlflow

from somlab.config import BOUND_MODELS, LEARNED_MODELS, SCRIPTED_MODELS, RunConfig
from somlab.tracking.liveness import process_alive
from somlab.tracking.store import RunNotFound, first_line, get_run, store_call

CHECKPOINT_PATH = "checkpoints/latest.pt"
SCRIPTED_NAMES = {
    name
    for registry in (SCRIPTED_MODELS, BOUND_MODELS)
    for names in registry.values()
    for name in names
}
CONFIG_PATH = "config.json"
CHECKPOINT_KEYS = {
    "config",
    "agent_kinds",
    "agents",
    "optimizers",
    "episodes_done",
    "generator_state",
    "torch_rng_state",
    "run_id",
}


def local_artifact_dir(artifact_uri: str) -> Path | None:
    """The folder of a ``file:`` (or plain path) artifact URI; None for remote stores."""
    parsed = urlparse(artifact_uri)
    if parsed.scheme == "file" and parsed.netloc in ("", "localhost"):
        return Path(unquote(parsed.path))
    if parsed.scheme == "" and artifact_uri.startswith("/"):
        return Path(artifact_uri)
    return None


class DiskFull(OSError):
    """A checkpoint did not fit on its disk; the previous one is kept. One line: where, and
    how much was needed."""

    def __str__(self) -> str:
        return str(self.strerror)


def save_atomically(state: dict[str, Any], path: Path) -> None:
    """Writes ``torch.save(state)`` to ``path`` so that ``path`` always holds a complete
    checkpoint: the bytes go to a temporary file in the same folder, are flushed to disk,
    then renamed over ``path`` (atomic on POSIX), and the folder entry is flushed too.
    A failed write (full disk, signal) removes its temporary file and leaves ``path`` as it
    was; a full disk raises :class:`DiskFull`. A write killed outright leaves its temporary
    file behind, named with its process id; the next write removes those of processes
    that are gone, never one that another live writer is still writing."""
    import torch

    path.parent.mkdir(parents=True, exist_ok=True)
    for leftover in path.parent.glob(f".{path.name}.*.tmp"):  # from a process killed mid-write
        if _abandoned(leftover.name.removeprefix(f".{path.name}.").removesuffix(".tmp")):
            leftover.unlink(missing_ok=True)
    buffer = io.BytesIO()
    torch.save(state, buffer)  # in memory first: its size is known before the disk is
    data = buffer.getbuffer()
    tmp = path.with_name(f".{path.name}.{os.getpid()}-{uuid.uuid4().hex}.tmp")
    try:
        with open(tmp, "xb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException as err:
        tmp.unlink(missing_ok=True)
        if isinstance(err, OSError) and err.errno in (errno.ENOSPC, errno.EDQUOT):
            free = shutil.disk_usage(path.parent).free
            raise DiskFull(
                err.errno,
                f"no space left on {path.parent}: {len(data) / 1e6:.1f} MB needed, "
                f"{free / 1e6:.1f} MB free; the previous checkpoint is kept",
            ) from None
        raise
    folder = os.open(path.parent, os.O_RDONLY)
    try:
        os.fsync(folder)
    finally:
        os.close(folder)


def _abandoned(writer: str) -> bool:
    """Whether the temporary file of ``writer`` (``<pid>-<hex>``, or an older ``<hex>``
    without a pid) is no live process's: its process is gone, or it is this one's."""
    pid, sep, _ = writer.partition("-")
    if not sep or not pid.isdigit():
        return True
    if int(pid) == os.getpid():
        return True
    return not process_alive(int(pid), None)


@dataclass
class LoadedRun:
    """A trained run read back: its id, config and networks (CPU unless told)."""

    run_id: str
    config: RunConfig
    agents: list
    info: Any


def load_checkpoint(run_id: str, device: str = "cpu") -> tuple[RunConfig, dict[str, Any]]:
    """A learned run's config and its latest checkpoint (loaded with ``weights_only=True``).

    Raises :class:`RunNotFound` (one line) for a missing run, a scripted player's or
    another kind of run, and a missing, unreadable or foreign checkpoint.
    """
    run = get_run(run_id)
    run_type = run.data.tags.get("somlab.type", "train")
    if run_type != "train":
        raise RunNotFound(f"run {run_id} is not a training run (somlab.type={run_type!r})")
    if run.data.params.get("model", "") not in LEARNED_MODELS:
        model = run.data.params.get("model", "?")
        what = "a scripted player's run" if model in SCRIPTED_NAMES else "not a training run"
        raise RunNotFound(f"run {run_id} is {what} (model={model!r}); it has no networks")
    download = mlflow.artifacts.download_artifacts
    try:
        with tempfile.TemporaryDirectory() as tmp:
            cfg_path = store_call(download, run_id=run_id, artifact_path=CONFIG_PATH, dst_path=tmp)
            config = RunConfig.from_dict(json.loads(Path(cfg_path).read_text()))
            ckpt_path = store_call(
                download, run_id=run_id, artifact_path=CHECKPOINT_PATH, dst_path=tmp
            )
            data = Path(ckpt_path).read_bytes()
    except (OSError, ValueError, mlflow.exceptions.MlflowException) as err:
        raise RunNotFound(
            f"run {run_id} has no readable somlab config/checkpoint ({first_line(err)})"
        ) from None
    state = _unpickle_checkpoint(data, run_id, device)
    config.train.device = device
    return config, state


SHIPPED_KEY = "shipped_from"
"""Key of a checkpoint made from an agents file (:func:`log_shipped_networks`): the file's
name and its weights' dtype. Such a checkpoint plays and cannot train on."""


def read_agents_file(path: Path) -> dict[str, Any]:
    """An agents file's contents, checked, its tensors on the CPU
    (:func:`somlab.evaluate.read_agents_file`, the format's one reader, here for the layers
    above evaluate's that may import only this package); ConfigError (one line) for a file
    that is not one."""
    from somlab.evaluate import read_agents_file as read  # torch: only when a file is read

    return read(Path(path))


def log_shipped_networks(run_id: str, shipped: dict[str, Any], name: str) -> None:
    """Gives run ``run_id`` (an imported one, which has no checkpoint) the networks of an
    agents file, ``shipped`` as :func:`read_agents_file` read it from the file ``name``: its
    config as ``config.json`` and a checkpoint of the weights, cast to float32, with no
    optimiser or generator state. It plays as the run did, within the file's rounding
    (float16 by default: the weights rounded to 11 significant bits), and
    :func:`somlab.runs.build_trainer` refuses to train it on."""
    agents = [
        {k: v.float() if v.is_floating_point() else v for k, v in sd.items()}
        for sd in shipped["agents"]
    ]
    state = {
        "config": shipped["config"],
        "agent_kinds": list(shipped["agent_kinds"]),
        "net_dims": dict(shipped["net_dims"]),
        "agents": agents,
        "optimizers": [],
        "episodes_done": dict(shipped.get("episodes_done", {})),
        "generator_state": None,
        "torch_rng_state": None,
        "run_id": run_id,
        SHIPPED_KEY: {"file": name, "dtype": str(shipped["dtype"])},
    }
    client = mlflow.tracking.MlflowClient()
    with tempfile.TemporaryDirectory() as tmp:
        (Path(tmp) / CONFIG_PATH).write_text(shipped["config"])
        store_call(client.log_artifact, run_id, str(Path(tmp) / CONFIG_PATH))
        ckpt = Path(tmp) / Path(CHECKPOINT_PATH).name
        save_atomically(state, ckpt)
        store_call(client.log_artifact, run_id, str(ckpt), str(Path(CHECKPOINT_PATH).parent))


def _unpickle_checkpoint(data: bytes, run_id: str, device: str) -> dict[str, Any]:
    """The checkpoint in ``data``, checked to be a whole somlab checkpoint of ``run_id``."""
    import torch

    try:
        state = torch.load(io.BytesIO(data), map_location=device, weights_only=True)
    except Exception as err:  # torch raises many types on bad bytes (pickle, zip, EOF)
        raise RunNotFound(
            f"run {run_id}: {CHECKPOINT_PATH} is corrupt or not a somlab checkpoint "
            f"({type(err).__name__}); resume from an earlier copy or train again"
        ) from None
    missing = CHECKPOINT_KEYS - set(state) if isinstance(state, dict) else CHECKPOINT_KEYS
    if missing:
        raise RunNotFound(
            f"run {run_id}: {CHECKPOINT_PATH} is not a somlab checkpoint (no {sorted(missing)[0]})"
        )
    if state["run_id"] != run_id:
        raise RunNotFound(
            f"run {run_id}: {CHECKPOINT_PATH} belongs to run {state['run_id']}, not to this one"
        )
    return state


def load_run(run_id: str, device: str = "cpu") -> LoadedRun:
    """The config and trained networks of ``run_id``. A checkpoint that loads but does not
    fit (no agents or not a list of them, a weight of the wrong shape, networks sized for
    another game) raises :class:`RunNotFound` in one line, before anything is played."""
    from somlab.factories import NetworkDims, build_game, load_agents, make_generator

    config, state = load_checkpoint(run_id, device)
    try:
        if not isinstance(state["agents"], list) or not state["agents"]:
            raise ValueError("it holds no agents")
        game = build_game(config, make_generator(config), batch_size=1)
        needed = NetworkDims.of(game, config)
        if "net_dims" in state and tuple(NetworkDims(**state["net_dims"])) != tuple(needed):
            raise ValueError(f"its networks are sized {state['net_dims']}, its game needs {needed}")
        agents = load_agents(state, config)
    except (ValueError, TypeError, KeyError, IndexError, AttributeError, RuntimeError) as err:
        raise RunNotFound(
            f"run {run_id}: {CHECKPOINT_PATH} does not fit the run's config "
            f"({first_line(err, 160)}); train it again"
        ) from None
    return LoadedRun(run_id, config, agents, get_run(run_id).info)
