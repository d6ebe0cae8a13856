"""One run as somlab writes it to MLflow: made once, tagged, then its points, checkpoints, end.

:class:`TrainingRun` is the active run of a training or an evaluation: its tags (game,
model, seed, git commit, run type, its owner), params and config artifact, points with a
heartbeat, checkpoints and end. On a tracking server its deliveries go through an
:class:`~somlab.outbox.Outbox`, so that the run keeps training while the server is away.
:func:`create_run` makes a run exactly once even when the connection breaks after the
server made it.
"""

from __future__ import annotations

import subprocess
import time
import uuid
from pathlib import Path
from typing import Any

import mlflow
from mlflow.entities import Metric, RunTag
from mlflow.tracking import MlflowClient
from mlflow.tracking.context import registry as context_registry

from somlab.config import RunConfig
from somlab.outbox import Outbox
from somlab.tracking.checkpoints import (
    CHECKPOINT_PATH,
    CONFIG_PATH,
    local_artifact_dir,
    save_atomically,
)
from somlab.tracking.liveness import FAILURE_TAG, HEARTBEAT_TAG, claim_run, owner_tags
from somlab.tracking.store import (
    NOTE_TAG,
    FailFast,
    experiment_id,
    fail_fast,
    first_line,
    outage_limit_s,
    project_root,
    setup,
    store_call,
)

BUDGET_TAG = "somlab.episodes"
"""The training budget of a run that was extended past the ``episodes`` it was created with
(``somlab train --resume RUN --episodes N``): MLflow's params cannot change, so the budget it
trains to now is this tag (:func:`run_budget`), and its config.json artifact is rewritten."""


CREATION_TAG = "somlab.creation"
"""A fresh id on each run that :func:`create_run` makes, to find it again after a broken
connection."""


def create_run(
    experiment: str,
    run_name: str | None,
    tags: dict[str, str],
    client: MlflowClient | None = None,
) -> Any:
    """A new run in ``experiment``, made exactly once, even when the connection to a tracking
    server breaks after the server made it.

    MLflow does not send a CreateRun again once the request may have reached the server,
    since a second one would make a second run: a connection reset (as a server closing an
    idle keep-alive connection just as the request goes out) fails the caller at once. Here
    the run carries a fresh :data:`CREATION_TAG`; after an outage the server is asked for a
    run with that tag, and the request is sent again only if there is none. Gives up, with
    the last error, after :func:`outage_limit_s`, like a training run.
    """
    client = client or MlflowClient()
    creation = uuid.uuid4().hex
    tags = {**tags, CREATION_TAG: creation}
    sent = False

    def attempt() -> Any:
        nonlocal sent
        if sent:
            found = client.search_runs(
                [experiment], f"tags.`{CREATION_TAG}` = '{creation}'", max_results=1
            )
            if found:
                return found[0]
        sent = True
        return client.create_run(experiment, run_name=run_name, tags=tags)

    return store_call(attempt)


def run_note(config: RunConfig, run_type: str, tags: dict[str, str]) -> str:
    """What a run is, for the MLflow UI's description: game, model(s), seed, episodes,
    phase, and the profile, job, study, sweep or ablation it belongs to."""
    models = config.model if not config.opponent else f"{config.model} against {config.opponent}"
    kind = {"train": "training", "eval": "evaluation"}.get(run_type, run_type)
    parts = [f"{config.game.capitalize()}: {models}, seed {config.seed}, {kind}"]
    if run_type == "train":
        if config.is_scripted:
            parts.append(f"scripted players (a yardstick), {config.episodes:,} episodes")
        else:
            parts.append(f"{config.episodes:,} episodes")
            if config.game == "recipe" and config.train.recipe_pretrain_episodes:
                pre = config.train.recipe_pretrain_episodes
                parts.append(f"after {pre:,} of pre-training on the no-overlap variant")
    for tag, label in (
        ("somlab.profile", "profile"),
        ("somlab.job", "job"),
        ("somlab.study", "study"),
        ("somlab.sweep", "sweep"),
        ("somlab.ablation", "ablation"),
        ("somlab.source_run", "of run"),
    ):
        if tags.get(tag):
            parts.append(f"{label} {tags[tag]}")
    return "; ".join(parts) + "."


def git_commit() -> str:
    try:
        out = subprocess.run(
            ["git", "rev-parse", "HEAD"],
            capture_output=True,
            text=True,
            cwd=Path(__file__).resolve().parent,
            timeout=5,
        )
        commit = out.stdout.strip()
        dirty = subprocess.run(
            ["git", "status", "--porcelain", "--untracked-files=no"],
            capture_output=True,
            text=True,
            timeout=5,
            cwd=Path(__file__).resolve().parent,
        ).stdout.strip()
        return (commit + ("-dirty" if dirty else "")) if commit else "unknown"
    except (OSError, subprocess.SubprocessError):
        return "unknown"


def run_budget(run: Any) -> int:
    """The episodes ``run`` trains to (Recipe: of its adversarial phase): its
    :data:`BUDGET_TAG` where it was extended, else its ``episodes`` param (0 when neither)."""
    value = run.data.tags.get(BUDGET_TAG) or run.data.params.get("episodes") or 0
    return int(value)


class TrainingRun:
    """An active MLflow run of somlab: params, metrics, config and checkpoint artifacts.

    The run is tagged with its owner (:func:`owner_tags`) when it starts or resumes, and
    every logged point renews the heartbeat, so :func:`run_liveness` can tell a live run
    from one left RUNNING by a dead process.

    On a tracking server, points, checkpoints and the run's end go through an
    :class:`~somlab.outbox.Outbox`: while the server is away the run keeps training, and
    they arrive in order once it is back. A checkpoint is first saved under
    ``$SOMLAB_HOME/outbox/<run id>/``, then uploaded. An outage longer than
    :func:`outage_limit_s` raises :class:`~somlab.outbox.ServerAway`.
    """

    def __init__(
        self,
        config: RunConfig,
        run_type: str = "train",
        extra_tags: dict[str, str] | None = None,
        run_name: str | None = None,
        nested: bool = False,
        resume_run_id: str | None = None,
    ) -> None:
        self.config = config
        uri = setup()
        self.client = MlflowClient(uri)
        remote = uri.startswith(("http://", "https://"))
        self.outbox = Outbox(outage_limit_s()) if remote else None
        if resume_run_id is not None:  # continue the same run: params and config are there
            claim_run(resume_run_id)  # before anything is written: one writer per run
            self.run = store_call(mlflow.start_run, run_id=resume_run_id)
            self.run_id = resume_run_id
            extended = config.episodes != run_budget(self.run)

            def resumed_writes() -> None:
                mlflow.set_tags(owner_tags())
                if extended:  # trained past its budget: the new one, and the config with it
                    mlflow.set_tag(BUDGET_TAG, str(config.episodes))
                    mlflow.log_text(config.to_json(), CONFIG_PATH)

            self._first_writes(resumed_writes)
            return
        exp = experiment_id(config.game)
        tags = {
            "game": config.game,
            "model": config.model,
            "opponent": config.opponent_model,
            "seed": str(config.seed),
            "git_commit": git_commit(),
            "somlab.type": run_type,
            **owner_tags(),
        }
        tags.update(extra_tags or {})
        tags.setdefault(NOTE_TAG, run_note(config, run_type, tags))
        if nested and mlflow.active_run() is not None:
            tags.setdefault("mlflow.parentRunId", mlflow.active_run().info.run_id)
        # the tags mlflow.start_run would add itself: user, source, ...
        tags = context_registry.resolve_tags(tags)
        made = create_run(exp, run_name or config.run_name, tags, self.client)
        self.run = mlflow.start_run(run_id=made.info.run_id, nested=nested)
        self.run_id = self.run.info.run_id

        def first_writes() -> None:
            mlflow.log_params({**config.flat(), **config.effective()})
            mlflow.log_text(config.to_json(), CONFIG_PATH)

        self._first_writes(first_writes)

    def _first_writes(self, writes) -> None:
        """``writes()`` through :func:`store_call`; if the store refuses them (a read-only
        artifacts folder, a full disk), the run is ended FAILED where the store still takes
        that, and the one-line error raised."""
        try:
            store_call(writes)
        except BaseException as err:
            try:
                with FailFast():
                    mlflow.set_tag(FAILURE_TAG, first_line(err))
                    mlflow.end_run(status="FAILED")
            except Exception:  # the store takes nothing: its error below says why
                pass
            raise

    def log_metrics(self, metrics: dict[str, float], step: int) -> None:
        """The point ``metrics`` at ``step`` (NaN dropped) and a new heartbeat, in one write."""
        now = time.time()
        points = [
            Metric(k, float(v), int(now * 1000), int(step)) for k, v in metrics.items() if v == v
        ]
        heartbeat = RunTag(HEARTBEAT_TAG, f"{now:.3f}")
        self._send(self.client.log_batch, self.run_id, metrics=points, tags=[heartbeat])

    def _send(self, call, *args, key: str | None = None, **kwargs) -> None:
        if self.outbox is None:
            store_call(call, *args, **kwargs)
        else:
            self.outbox.send(fail_fast(call, *args, **kwargs), key=key)

    @property
    def local_checkpoint(self) -> Path:
        """Where a checkpoint for a tracking server is saved before its upload."""
        return project_root() / "outbox" / self.run_id / Path(CHECKPOINT_PATH).name

    def log_checkpoint(self, state: dict[str, Any]) -> None:
        """Saves ``state`` (with this run's id) as ``checkpoints/latest.pt``.

        On a local artifact store (the embedded default) the file is replaced atomically
        (:func:`save_atomically`): a crash or a full disk leaves the previous checkpoint.
        A remote store (S3, an MLflow server) gets a finished local file
        (:attr:`local_checkpoint`, saved atomically) uploaded; on a tracking server the
        upload waits behind the points logged before it, and a newer checkpoint replaces
        one still waiting. How a failed upload leaves the old object is up to that store.
        """
        state = dict(state, run_id=self.run_id)
        folder = local_artifact_dir(self.run.info.artifact_uri)
        if folder is not None:
            save_atomically(state, folder / CHECKPOINT_PATH)
            return
        save_atomically(state, self.local_checkpoint)
        parent = str(Path(CHECKPOINT_PATH).parent)
        self._send(
            self.client.log_artifact,
            self.run_id,
            str(self.local_checkpoint),
            parent,
            key="checkpoint",
        )

    def log_table(self, rows: list[dict[str, Any]], name: str) -> None:
        import pandas as pd

        mlflow.log_table(pd.DataFrame(rows), artifact_file=name)

    def log_dict(self, data: dict[str, Any], name: str) -> None:
        mlflow.log_dict(data, name)

    def end(self, status: str = "FINISHED") -> None:
        """Ends the run with ``status`` once everything waiting has been delivered (on a
        tracking server that is away: waits up to :func:`outage_limit_s`, then
        :class:`~somlab.outbox.ServerAway`); ``mlflow.end_run`` sets the status."""
        if self.outbox is not None:
            self.outbox.drain()
            self.local_checkpoint.unlink(missing_ok=True)
        mlflow.end_run(status=status)

    def abandon(self) -> None:
        """Leaves the run as the server has it (RUNNING, its heartbeat growing stale) and
        this process free to start another: after :class:`~somlab.outbox.ServerAway`."""
        try:
            with FailFast():
                mlflow.end_run(status="KILLED")
        except Exception:  # the server is away; the active-run stack is cleared all the same
            pass
