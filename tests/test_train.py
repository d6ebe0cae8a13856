"""The trainer: determinism, phases, checkpoint contents, the wall-clock limit, devices."""

from __future__ import annotations

import copy
import hashlib

import pytest
import torch

from somlab import tracking
from somlab.config import RunConfig, apply_overrides
from somlab.factories import load_agents
from somlab.train import Trainer

DEVICES = ["cpu"] + (["cuda"] if torch.cuda.is_available() else [])


def tiny(game: str = "coin", model: str = "som", **over) -> RunConfig:
    base = {
        "train.batch_size": 8,
        "train.log_every": 8,
        "train.ppo_minibatches": 2,
        "train.ppo_epochs": 2,
        "inference.num_steps": 2,
        "net.hidden_size": 8,
        "train.recipe_pretrain_episodes": 8,
    }
    base.update(over)
    return apply_overrides(RunConfig(game=game, model=model, episodes=16), base)


def param_hash(trainer: Trainer) -> str:
    h = hashlib.sha256()
    for agent in trainer.agents:
        for name, p in sorted(agent.state_dict().items()):
            h.update(name.encode())
            h.update(p.detach().cpu().numpy().tobytes())
    return h.hexdigest()


@pytest.mark.parametrize(
    "game,model", [("coin", "som"), ("recipe", "spp"), ("door", "ipp"), ("door", "som")]
)
def test_same_seed_same_parameters(game, model):
    a, b = Trainer(tiny(game, model)), Trainer(tiny(game, model))
    a.run()
    b.run()
    assert param_hash(a) == param_hash(b)
    c = Trainer(apply_overrides(tiny(game, model), {"seed": 1}))
    c.run()
    assert param_hash(c) != param_hash(a)


def test_training_changes_parameters_and_logs_each_interval():
    logged = []
    trainer = Trainer(tiny(), log=lambda m, s: logged.append((s, m)))
    before = param_hash(trainer)
    trainer.run()
    assert param_hash(trainer) != before
    assert [s for s, _ in logged] == [8, 16]
    assert {"train/reward", "coin/self", "som/inference_acc", "losses/policy"} <= set(logged[-1][1])
    # each point's rate is its own interval's: 8 episodes over the seconds since the last
    # point, not the mean since the start (which a pause of the process would drag down)
    walls = [m[tracking.WALL_KEY] for _, m in logged]
    rates = [m[tracking.INTERVAL_RATE_KEY] for _, m in logged]
    assert rates[0] == pytest.approx(8 / walls[0], rel=1e-3)
    assert rates[1] == pytest.approx(8 / (walls[1] - walls[0]), rel=1e-3)


def test_recipe_phases_and_som_starts_from_pretrained_nom():
    config = tiny("recipe", "som", **{"opponent": "nom", "train.recipe_frozen_episodes": 8})
    logged = []
    trainer = Trainer(config, log=lambda m, s: logged.append((s, m)))
    assert [p[0] for p in trainer.phases()] == ["pretrain", "frozen", "train"]
    assert trainer.total_episodes() == sum(p[1] for p in trainer.phases()) == 8 + 8 + 16
    assert [a.kind for a in trainer.agents] == ["nom", "nom"]  # SOM pre-trains as NOM
    trainer.run()
    assert [a.kind for a in trainer.agents] == ["som", "nom"]
    steps = [(s, any(k.startswith("pretrain/") for k in m)) for s, m in logged]
    assert steps[0] == (8, True)
    # the adversarial x-axis counts frozen then training episodes
    assert [s for s, pre in steps if not pre] == [8, 16, 24]


def test_checkpoint_holds_everything_to_rebuild():
    saved = []
    trainer = Trainer(tiny("door", "spp"), checkpoint=saved.append)
    trainer.run()
    state = saved[-1]
    assert set(state) >= {
        "agents",
        "optimizers",
        "generator_state",
        "torch_rng_state",
        "episodes_done",
        "agent_kinds",
        "config",
    }
    assert state["episodes_done"]["train"] == 16
    assert len(state["agents"]) == 5  # the Door pool
    agents = load_agents(state, trainer.config)
    for mine, loaded in zip(trainer.agents, agents, strict=True):
        for (k, v), (k2, v2) in zip(
            mine.state_dict().items(), loaded.state_dict().items(), strict=True
        ):
            assert k == k2 and torch.equal(v, v2)


def test_time_limit_stops_with_a_final_log_and_checkpoint():
    config = apply_overrides(tiny(), {"episodes": 10**6, "train.time_limit_s": 0.5})
    logged, saved = [], []
    trainer = Trainer(config, log=lambda m, s: logged.append((s, m)), checkpoint=saved.append)
    trainer.run()
    assert trainer.stopped_early
    assert logged[-1][1]["perf/stopped_early"] == 1.0
    assert saved and saved[-1]["episodes_done"]["train"] == logged[-1][0]


@pytest.mark.parametrize("device", DEVICES)
def test_runs_on_device(device):
    trainer = Trainer(tiny(**{"train.device": device}))
    metrics = trainer.run()
    assert next(trainer.agents[0].parameters()).device.type == device
    assert metrics["train/reward"] == metrics["train/reward"]  # finite, not NaN


@pytest.mark.parametrize("game,model", [("coin", "som"), ("recipe", "som"), ("door", "spp")])
def test_resume_from_a_checkpoint_is_exact(game, model):
    """A run continued from its mid-run checkpoint ends bitwise like the uninterrupted run."""
    over = {"episodes": 32, "train.checkpoint_every": 8, "train.log_every": 16}
    if game == "recipe":  # the checkpoint at 8 falls inside pre-training (SOM still a NOM)
        over["opponent"] = "nom"
    config = apply_overrides(tiny(game, model), over)
    logged, saved = [], []
    # deepcopy: a state_dict shares storage with the live parameters (tracking serialises it
    # at once; here it is kept in memory)
    full = Trainer(
        config,
        log=lambda m, s: logged.append((s, m)),
        checkpoint=lambda state: saved.append(copy.deepcopy(state)),
    )
    full.run()
    middle = saved[1]  # after 16 episodes of the first phase
    resumed_logs = []
    resumed = Trainer(config, log=lambda m, s: resumed_logs.append((s, m)))
    resumed.load_state_dict(middle)
    resumed.run()
    assert param_hash(resumed) == param_hash(full)

    def strip(points):
        return [(s, {k: v for k, v in m.items() if "perf/" not in k}) for s, m in points]

    assert strip(resumed_logs) == strip(logged)[len(logged) - len(resumed_logs) :]
    assert resumed_logs  # something was logged after the resume point
