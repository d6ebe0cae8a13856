"""Are two training runs the same? Their metric histories (every key but the timings,
``perf/*`` and a phase's ``pretrain/perf/*``) and the tensors of their final checkpoints,
compared exactly.

    .venv/bin/python experiments/same_runs.py STORE_A RUN_A STORE_B RUN_B

A store is an MLflow tracking URI or a folder holding ``mlflow.db`` (a ``SOMLAB_HOME``). Used
to check that a change of the code leaves a seed's run bit for bit as it was: train the same
command on the commit before and after (each with its own ``SOMLAB_HOME``), then compare.
Exit status 0 when the runs are the same, 1 when they differ.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
from pathlib import Path

import torch
from mlflow.tracking import MlflowClient


def client_of(store: str) -> MlflowClient:
    if "://" in store:
        return MlflowClient(store)
    return MlflowClient(f"sqlite:///{Path(store).resolve() / 'mlflow.db'}")


def is_timing(key: str) -> bool:
    """``perf/...`` or a phase's ``pretrain/perf/...``: a timing, not a result."""
    return "perf" in key.split("/")[:-1]


def histories(client: MlflowClient, run_id: str) -> dict[str, list[tuple[int, float]]]:
    keys = [k for k in client.get_run(run_id).data.metrics if not is_timing(k)]
    return {
        k: [
            (m.step, m.value)
            for m in sorted(client.get_metric_history(run_id, k), key=lambda m: m.step)
        ]
        for k in sorted(keys)
    }


def tensors(client: MlflowClient, run_id: str) -> dict[str, torch.Tensor]:
    with tempfile.TemporaryDirectory() as tmp:
        path = client.download_artifacts(run_id, "checkpoints/latest.pt", tmp)
        state = torch.load(path, weights_only=True, map_location="cpu")
    return {
        f"agent{i}/{name}": value
        for i, agent in enumerate(state["agents"])
        for name, value in agent.items()
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("store_a")
    parser.add_argument("run_a")
    parser.add_argument("store_b")
    parser.add_argument("run_b")
    args = parser.parse_args(argv)
    a, b = client_of(args.store_a), client_of(args.store_b)
    ha, hb = histories(a, args.run_a), histories(b, args.run_b)
    ta, tb = tensors(a, args.run_a), tensors(b, args.run_b)
    differing = sorted(k for k in set(ha) | set(hb) if ha.get(k) != hb.get(k))
    unequal = sorted(
        k for k in set(ta) | set(tb) if k not in ta or k not in tb or not torch.equal(ta[k], tb[k])
    )
    points = sum(len(v) for v in ha.values())
    print(
        f"{len(ha)} metrics ({points} points): {len(differing)} differ"
        + (f" ({', '.join(differing)})" if differing else "")
    )
    print(
        f"{len(ta)} checkpoint tensors: {len(unequal)} differ"
        + (f" ({', '.join(unequal[:5])}{', ...' if len(unequal) > 5 else ''})" if unequal else "")
    )
    same = not differing and not unequal
    print("the same run" if same else "different runs")
    return 0 if same else 1


if __name__ == "__main__":
    sys.exit(main())
