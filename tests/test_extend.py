"""Extending a finished run: ``somlab train --resume RUN --episodes N`` with N above the run's
budget trains the same MLflow run on from its last checkpoint to N, and ends bit for bit as
the run trained to N from the start: the same networks, optimiser states and RNG states, and
the same metric points at every step that run logged (the extended run keeps, besides, the
point its first budget ended on). Coin, and Recipe with its pre-training phase; both budgets
end between two log points, where the open interval must survive in the checkpoint."""

from __future__ import annotations

import pytest
import torch
from mlflow.tracking import MlflowClient

from somlab import tracking
from tests.cli_helpers import main_exit, set_options

SMALL = set_options(
    "train.batch_size=8",
    "train.log_every=20",  # budgets of 48 and 96 episodes end between two log points
    "train.checkpoint_every=32",
    "net.hidden_size=8",
    "train.ppo_epochs=1",
    "train.threads=1",
    "train.compile=off",
)
GAMES = {
    "coin": ["--game", "coin", "--model", "som"],
    "recipe": [
        "--game",
        "recipe",
        "--model",
        "som",
        "--opponent",
        "nom",
        "--set",
        "train.recipe_pretrain_episodes=24",
        "--set",
        "train.recipe_frozen_episodes=8",
    ],
}


def train(capsys, *args: str) -> str:
    assert main_exit(["train", *args]) == 0
    return capsys.readouterr().out.strip().splitlines()[-1].split()[-1]


def histories(run_id: str) -> dict[str, dict[int, float]]:
    client = MlflowClient(tracking.setup())
    keys = [k for k in client.get_run(run_id).data.metrics if "perf/" not in k]
    return {
        k: {m.step: m.value for m in client.get_metric_history(run_id, k)} for k in sorted(keys)
    }


def tensors(state) -> dict[str, torch.Tensor]:
    out = {}
    for i, agent in enumerate(state["agents"]):
        out |= {f"agent{i}/{k}": v for k, v in agent.items()}
    for i, opt in enumerate(state["optimizers"]):
        for p, s in (opt or {}).get("state", {}).items():
            out |= {f"opt{i}/{p}/{k}": torch.as_tensor(v) for k, v in s.items()}
    out["generator"] = state["generator_state"]
    out["torch_rng"] = state["torch_rng_state"]
    return out


@pytest.mark.slow
@pytest.mark.parametrize("game", sorted(GAMES))
def test_an_extended_run_is_the_run_trained_to_its_new_budget(game, somlab_home, capsys):
    straight = train(capsys, *GAMES[game], "--seed", "5", "--episodes", "96", *SMALL)
    first = train(capsys, *GAMES[game], "--seed", "5", "--episodes", "48", *SMALL)
    assert train(capsys, "--resume", first, "--episodes", "96") == first  # the same run

    run = tracking.get_run(first)
    assert run.info.status == "FINISHED" and tracking.run_budget(run) == 96
    assert run.data.params["episodes"] == "48"  # MLflow's params never change
    config, state = tracking.load_checkpoint(first)
    assert config.episodes == 96 and state["episodes_done"]["train"] == 96

    a, b = tensors(state), tensors(tracking.load_checkpoint(straight)[1])
    assert a.keys() == b.keys()
    assert all(torch.equal(a[k], b[k]) for k in a), [k for k in a if not torch.equal(a[k], b[k])]

    extended, reference = histories(first), histories(straight)
    assert extended.keys() == reference.keys()
    for key, points in reference.items():
        # every point of the run trained to 96, the same; plus the first budget's end
        assert {s: extended[key][s] for s in points} == points, key
        # (Recipe: its train phase logs on from the 8 frozen episodes)
        assert set(extended[key]) - set(points) <= {48 + (8 if game == "recipe" else 0)}, key


def test_extending_refuses_a_cut_and_a_finished_run_without_more_episodes(somlab_home, capsys):
    run_id = train(capsys, *GAMES["coin"], "--seed", "1", "--episodes", "16", *SMALL)
    assert main_exit(["train", "--resume", run_id]) == 2
    assert "has already finished its 16 episodes" in capsys.readouterr().err
    assert main_exit(["train", "--resume", run_id, "--episodes", "8"]) == 2
    assert "is below run" in capsys.readouterr().err
    assert main_exit(["train", "--resume", run_id, "--episodes", "16"]) == 2
    assert tracking.run_budget(tracking.get_run(run_id)) == 16  # nothing was written


def test_a_continued_run_s_bar_starts_at_its_checkpoint():
    import io

    from tqdm import tqdm

    from somlab.runs import start_bar

    out = io.StringIO()
    bar = tqdm(total=0, file=out, unit="ep", unit_scale=True, mininterval=0)
    start_bar(bar, 3_000_000, 2_119_680)
    bar.update(1024)
    assert bar.n == 2_119_680 + 1024 and bar.total == 3_000_000
    assert "2.12M/3.00M" in out.getvalue()
    assert bar.format_dict["initial"] == 2_119_680  # the rate counts this process's episodes
    start_bar(bar, 96, 0)
    assert bar.n == 0 and bar.total == 96
    bar.close()
