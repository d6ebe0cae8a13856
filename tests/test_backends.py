"""The two backends (``train.backend``) against each other, through the trainer's interface.

The reference backend (somlab.reference: Algorithm 1 per agent, one ``torch.optim.Adam``
each) and the pooled one (somlab.learner.PooledBackend: agents of one kind stacked) play the
same batches from the same seed (actions, estimates, recurrent inputs and predictions equal;
logits close in float32), take the same updates (float64: parameters, Adam states, loss
terms, the generator's state) and, inside the Trainer, give the same metric histories and
parameters. The pooled Trainer is also pinned to the commit before the backends existed,
and checkpoints continue on either backend.
"""

from __future__ import annotations

import copy
import dataclasses
import hashlib
import json

import numpy as np
import pytest
import torch

from somlab.backend.records import InferenceSettings, Rollout
from somlab.config import ConfigError, GameConfig, RunConfig, apply_overrides
from somlab.evaluate import evaluate
from somlab.factories import (
    SCRIPTED_ID,
    NetworkDims,
    build_agents,
    build_game,
    draw_agent_ids,
    learner_kinds,
)
from somlab.games import make
from somlab.learner import PooledBackend
from somlab.models.agents import MODEL_KINDS
from somlab.reference import ReferenceBackend
from somlab.replay.record import record_episodes
from somlab.train import Trainer
from tests.models import single_thread  # noqa: F401 (autouse fixture)
from tests.models.test_pool import close, game_dims, gen, make_agents, rollout_for, tiny_config
from tests.test_rollout import DoorAtTheDoor


def both(agents, config: RunConfig, dtype: torch.dtype = torch.float32):
    """A pooled and a reference backend, each on its own copy of ``agents``."""
    copies = [[copy.deepcopy(a).to(dtype) for a in agents] for _ in range(2)]
    return PooledBackend(copies[0], config), ReferenceBackend(copies[1], config)


# --------------------------------------------------------------------------- play

PLAY_CASES = [("door", [k] * 5) for k in MODEL_KINDS] + [
    ("coin", ["som", "som"]),
    ("coin", ["spp", "spp"]),
    ("recipe", ["som", "nom"]),  # two kinds: two pools of one
    ("recipe", ["ipp", "som"]),
]


@pytest.mark.parametrize(
    "game_name,kinds", PLAY_CASES, ids=[f"{g}-{k[0]}-{k[-1]}" for g, k in PLAY_CASES]
)
def test_play_gives_the_same_batch(game_name: str, kinds: list[str]):
    B = 16
    settings = InferenceSettings.of(num_steps=3, lr=0.5, temperature=1.0)
    agents = make_agents(kinds, game_dims(game_name), seed=13)

    def fresh_game():
        if game_name == "door":
            return DoorAtTheDoor(B, seed=14)
        return make(game_name, batch_size=B, seed=14)

    config = RunConfig(game=game_name, game_options=GameConfig(door_pool_size=5))
    ids = draw_agent_ids(config, B, gen(15), torch.device("cpu"))
    pooled, reference = both(agents, config)
    ro = pooled.play(fresh_game(), ids, gen(16), settings)
    ref = reference.play(fresh_game(), ids, gen(16), settings)
    if game_name == "door":
        assert not ro.step_valid.all()  # early ends: frozen estimates are exercised
    for name in ("first_mover", "acting", "actions", "rewards", "step_valid", "goals"):
        assert torch.equal(getattr(ro, name), getattr(ref, name)), name
    assert torch.equal(ro.dense_obs(), ref.dense_obs())
    close(ro.logp, ref.logp)
    close(ro.values, ref.values)
    assert (ro.estimate is None) == (ref.estimate is None) == ("som" not in kinds)
    if ro.estimate is not None:
        assert torch.equal(ro.estimate, ref.estimate)
        assert len(set(ro.estimate[ro.estimate >= 0].tolist())) > 1  # estimates that vary
    assert ro.z_other_in.keys() == ref.z_other_in.keys()
    for s, z in ro.z_other_in.items():
        assert torch.equal(z, ref.z_other_in[s])
    torch.testing.assert_close(ro.pred_correct, ref.pred_correct, equal_nan=True, rtol=0, atol=0)
    assert (~ro.pred_correct.isnan()).any() == any(k in ("ipp", "spp") for k in kinds)
    assert ro.stats.keys() == ref.stats.keys()
    for k, v in ro.stats.items():
        assert torch.equal(v, ref.stats[k]), k


RECORD_CASES = [
    ("door", ["spp"] * 5, "spp"),  # SPP's opponent network predicts; early ends
    ("coin", ["som", "som"], "som"),
    ("recipe", ["ipp", "som"], "som"),
    ("recipe", ["som"], "doubled-first"),  # a scripted opponent in slot 1 (issue #29)
]


@pytest.mark.parametrize(
    "game_name,kinds,opponent", RECORD_CASES, ids=[f"{g}-{k[0]}-{o}" for g, k, o in RECORD_CASES]
)
def test_play_gives_the_same_step_records(game_name: str, kinds: list[str], opponent: str):
    """A recorder (the replays') sees the same steps on either backend: the same movers,
    actions and live rows, and estimates, policies and predictions within float32 rounding;
    NaN where none (a script's policy, the predictions of kinds that make none). Recording
    changes nothing of the batch."""
    B = 12
    settings = InferenceSettings.of(num_steps=3, lr=0.5)
    agents = make_agents(kinds, game_dims(game_name), seed=23)
    config = RunConfig(
        game=game_name,
        model=kinds[0],
        opponent=opponent if game_name == "recipe" else "",
        game_options=GameConfig(door_pool_size=5),
    )
    ids = draw_agent_ids(config, B, gen(24), torch.device("cpu"))

    def fresh_game():
        return DoorAtTheDoor(B, seed=25) if game_name == "door" else make(game_name, B, seed=25)

    records: dict[str, list] = {}
    for backend in both(agents, config):
        kept = records.setdefault(type(backend).__name__, [])
        ro = backend.play(fresh_game(), ids, gen(26), settings, recorder=kept.append)
        plain = backend.play(fresh_game(), ids, gen(26), settings)
        assert torch.equal(ro.actions, plain.actions) and torch.equal(ro.logp, plain.logp)
    pooled, reference = records["PooledBackend"], records["ReferenceBackend"]
    assert len(pooled) == len(reference) == fresh_game().max_steps
    for mine, ref in zip(pooled, reference, strict=True):
        assert mine.t == ref.t
        for name in ("acting", "actions", "live"):
            assert torch.equal(getattr(mine, name), getattr(ref, name)), (mine.t, name)
        for name in ("policy", "predicted", "estimate_logits"):
            close(getattr(mine, name), getattr(ref, name), equal_nan=True, msg=name)
    scripted_moves = torch.stack([r.acting == 1 for r in pooled]) & (opponent == "doubled-first")
    assert bool(torch.stack([r.policy.isnan().all(-1) for r in pooled])[scripted_moves].all())
    predicts = any(k in ("ipp", "spp") for k in kinds)
    assert bool(torch.stack([(~r.predicted.isnan()).any() for r in pooled]).any()) == predicts


# --------------------------------------------------------------------------- learn


def as_double(ro: Rollout) -> Rollout:
    out = copy.copy(ro)
    for name in ("obs", "logp", "values", "rewards"):
        if getattr(ro, name) is not None:
            setattr(out, name, getattr(ro, name).double())
    out.z_other_in = {s: z.double() for s, z in ro.z_other_in.items()}
    if ro.obs_rows is not None:
        out.obs_rows = dataclasses.replace(ro.obs_rows, val=ro.obs_rows.val.double())
    return out


LEARN_CASES = [("door", k, 5, 12) for k in MODEL_KINDS] + [
    ("door", "som", 5, 3),  # agents without episodes, and with fewer minibatches than others
    ("door", "spp", 5, 3),
    ("coin", "som", 2, 8),
    ("coin", "ipp", 2, 8),
]


@pytest.mark.parametrize("algorithm", ["ppo", "a2c"])
@pytest.mark.parametrize(
    "game,kind,P,B", LEARN_CASES, ids=[f"{g}-{k}-B{b}" for g, k, _, b in LEARN_CASES]
)
def test_learn_takes_the_same_updates(game, kind, P, B, algorithm):
    """Two batches' updates (PPO epochs and minibatches, per-agent clipping, L2 weight
    decay, Adam) in float64: parameters, Adam states, loss terms and the generator's state
    agree; the minibatches are the very same draws."""
    config = tiny_config(
        game,
        kind,
        **{"train.algorithm": algorithm, "train.max_grad_norm": 0.05, "train.weight_decay": 1e-3},
    )
    agents = make_agents([kind] * P, game_dims(game), seed=19)
    rollouts = [as_double(rollout_for(game, agents, B, seed=s)) for s in (20, 21)]
    pooled, reference = both(agents, config, torch.float64)
    num_goals = game_dims(game)[1]
    g_pooled, g_reference = gen(22), gen(22)
    for ro in rollouts:
        stats_pooled = pooled.learn(ro, num_goals, g_pooled)
        stats_reference = reference.learn(ro, num_goals, g_reference)
        assert set(stats_pooled) == set(stats_reference)
        for k, v in stats_reference.items():
            assert stats_pooled[k] == pytest.approx(v, rel=1e-9, abs=1e-12), k
    counts = torch.bincount(rollouts[-1].agent_ids.flatten(), minlength=P).tolist()
    if B == 3:
        assert 0 in counts and len(set(counts)) > 2  # the uneven case is exercised
    assert torch.equal(g_pooled.get_state(), g_reference.get_state())
    for i, (mine, ref) in enumerate(zip(pooled.agents, reference.agents, strict=True)):
        for (name, p), (_, q) in zip(mine.named_parameters(), ref.named_parameters(), strict=True):
            close(p, q, atol=1e-10, rtol=1e-9, msg=f"agent {i} {name}")
    for ours, theirs in zip(
        pooled.optimizer_state_dicts(), reference.optimizer_state_dicts(), strict=True
    ):
        assert ours["param_groups"] == theirs["param_groups"]
        assert set(ours["state"]) == set(theirs["state"])
        for j, st in theirs["state"].items():
            assert ours["state"][j]["step"] == st["step"]
            for key in ("exp_avg", "exp_avg_sq"):
                close(ours["state"][j][key], st[key], atol=1e-12, rtol=1e-9)


# --------------------------------------------------------------------------- trainer


def short_run(game: str, model: str, backend: str, **over) -> RunConfig:
    base = {
        "episodes": 48,
        "train.backend": backend,
        "train.batch_size": 16,
        "train.log_every": 16,
        "train.ppo_minibatches": 2,
        "net.hidden_size": 16,
        "inference.num_steps": 3,
    }
    base.update(over)
    return apply_overrides(RunConfig(game=game, model=model), base)


def train(config: RunConfig, **kw) -> tuple[Trainer, list[tuple[int, dict[str, float]]]]:
    """A Trainer of ``config`` run to the end, and its logged points (without timings)."""
    history: list[tuple[int, dict[str, float]]] = []

    def log(metrics: dict[str, float], step: int) -> None:
        history.append((step, {k: v for k, v in metrics.items() if "perf/" not in k}))

    trainer = Trainer(config, log=log, **kw)
    trainer.run()
    return trainer, history


TRAINER_CASES = [
    ("coin", "som", {}),
    ("recipe", "som", {"train.recipe_pretrain_episodes": 32}),  # NOM first, then SOM
    ("door", "som", {}),
    ("door", "spp", {}),
    ("coin", "ipp", {"train.algorithm": "a2c"}),
    pytest.param("door", "som", {"train.compile": "on"}, marks=pytest.mark.slow),  # compiled
]


@pytest.mark.parametrize(
    "game,model,over",
    TRAINER_CASES,
    ids=["coin-som", "recipe-som", "door-som", "door-spp", "coin-ipp", "door-compiled"],
)
def test_trainers_give_the_same_run(game: str, model: str, over: dict):
    """Three batches each, float32: the same logged points (every metric within float32
    rounding of the updates before it) and the same parameters."""
    pooled, h_pooled = train(short_run(game, model, "pooled", **over))
    reference, h_reference = train(short_run(game, model, "reference", **over))
    assert isinstance(pooled.backend, PooledBackend)
    assert isinstance(reference.backend, ReferenceBackend)
    assert [s for s, _ in h_pooled] == [s for s, _ in h_reference]
    assert len(h_pooled) >= 3
    for (step, ours), (_, theirs) in zip(h_pooled, h_reference, strict=True):
        assert set(ours) == set(theirs), step
        for k, v in theirs.items():
            assert ours[k] == pytest.approx(v, rel=1e-4, abs=1e-5, nan_ok=True), (step, k)
    for mine, ref in zip(pooled.agents, reference.agents, strict=True):
        assert mine.kind == ref.kind
        for (n, p), (_, q) in zip(mine.named_parameters(), ref.named_parameters(), strict=True):
            # Where a gradient nearly cancels, Adam's normalised step turns float32 rounding
            # (sparse against dense input sums, fused against per-agent Adam) into a visible
            # difference: allow it for a few elements in 10^3 (float64 above: 1e-9).
            far = (p - q).abs() > 1e-4 + 1e-4 * q.abs()
            assert far.float().mean() < 1e-3, n
            close(p, q, atol=5e-3, rtol=0, msg=n)
    for ours, theirs in zip(
        pooled.optimizer_state_dicts(), reference.optimizer_state_dicts(), strict=True
    ):
        assert ours["param_groups"] == theirs["param_groups"]
        assert [s["step"] for s in ours["state"].values()] == [
            s["step"] for s in theirs["state"].values()
        ]


# --------------------------------------------------------------------------- unchanged

PINNED_ON = ("2.13.0+cpu", "AVX2")
"""torch and the CPU kernels the digests below were computed with (one thread)."""

PINNED = {
    ("coin", "som"): "46f1a2359967807f",
    ("recipe", "som"): "bd298e85df6c7c20",
    ("door", "som"): "71d2d23ad909595a",
    ("door", "spp"): "c9d975c293ec7c07",
    ("coin", "ipp"): "091cd9657f046f07",
}
"""Digests of short pooled runs (:func:`run_digest`) computed at commit 4d6b62a, the last
before ``train.backend``: the default backend must give them bit for bit."""


def run_digest(trainer: Trainer, history: list) -> str:
    """sha256 (16 hex digits) of the parameters, the Adam states and the metric history."""
    h = hashlib.sha256()
    for agent in trainer.agents:
        for name, p in agent.state_dict().items():
            h.update(name.encode())
            h.update(p.detach().contiguous().numpy().tobytes())
    for state in trainer.state_dict()["optimizers"]:
        for _, st in sorted(state["state"].items()):
            for key in ("exp_avg", "exp_avg_sq"):
                h.update(st[key].numpy().tobytes())
            h.update(str(float(st["step"])).encode())
    points = [(s, sorted((k, v.hex()) for k, v in m.items())) for s, m in history]
    h.update(json.dumps(points).encode())
    return h.hexdigest()[:16]


@pytest.mark.skipif(
    (torch.__version__, torch.backends.cpu.get_cpu_capability()) != PINNED_ON,
    reason=f"digests pinned on torch/CPU kernels {PINNED_ON}",
)
@pytest.mark.parametrize(
    "game,model,over",
    TRAINER_CASES[:5],
    ids=["coin-som", "recipe-som", "door-som", "door-spp", "coin-ipp"],
)
def test_the_pooled_trainer_is_bit_for_bit_the_one_before_backends(game, model, over):
    config = short_run(game, model, "pooled", **over)
    assert config.train.backend == RunConfig().train.backend  # the default
    trainer, history = train(config)
    assert run_digest(trainer, history) == PINNED[game, model]


# --------------------------------------------------------------------------- eval, replays

EVAL_CASES = [
    ("coin", "som", {}),
    ("door", "spp", {}),
    ("recipe", "som", {"opponent": "doubled-first"}),
]


@pytest.mark.parametrize(
    "game,model,over", EVAL_CASES, ids=[f"{g}-{m}-{o.get('opponent', m)}" for g, m, o in EVAL_CASES]
)
def test_eval_and_replays_play_on_the_runs_backend(game, model, over, monkeypatch):
    """``somlab eval`` (:func:`~somlab.evaluate.evaluate`) and ``somlab replay``
    (:func:`~somlab.replay.record.record_episodes`) play through :meth:`Backend.play` of the
    backend ``train.backend`` names, and both backends give the same numbers: the same
    trace, the metrics within float32 rounding, the same replayed moves and beliefs within
    float32 rounding."""
    played: list[str] = []
    for cls in (PooledBackend, ReferenceBackend):

        def spy(self, *args, _play=cls.play, _name=cls.name, **kwargs):
            played.append(_name)
            return _play(self, *args, **kwargs)

        monkeypatch.setattr(cls, "play", spy)
    config = short_run(game, model, "pooled", **over)
    torch.manual_seed(31)
    dims = NetworkDims.of(build_game(config, gen(31), batch_size=1), config)
    agents = build_agents(config, dims, learner_kinds(config))
    got = {}
    for backend in ("pooled", "reference"):
        run = apply_overrides(config, {"train.backend": backend})
        got[backend] = (
            evaluate(run, agents, 20, seed=7),
            record_episodes(run, agents, 2, seed=7, batch_width=16),
        )
        assert played == [backend] * 3, played  # two batches of eval, one of replays
        played.clear()
    ((metrics, trace), episodes), ((ref_metrics, ref_trace), ref_episodes) = got.values()
    assert trace == ref_trace and len(trace) == 40
    assert set(metrics) == set(ref_metrics)
    for k, v in ref_metrics.items():
        assert metrics[k] == pytest.approx(v, rel=1e-5, abs=1e-6), k
    for mine, ref in zip(episodes, ref_episodes, strict=True):
        assert (mine.kinds, mine.agent_ids, mine.goals) == (ref.kinds, ref.agent_ids, ref.goals)
        assert [(st.t, st.acting, st.action) for st in mine.steps] == [
            (st.t, st.acting, st.action) for st in ref.steps
        ]
        for st, rt in zip(mine.steps, ref.steps, strict=True):
            for a, b in zip(st.beliefs, rt.beliefs, strict=True):
                assert (a is None) == (b is None)
                if a is not None:
                    np.testing.assert_allclose(a, b, atol=1e-5, rtol=1e-5)
    if "opponent" in over:  # the scripted slot: named by its script, no belief, agent id -1
        assert episodes[0].kinds == ("som", "doubled-first")
        assert episodes[0].agent_ids == (0, SCRIPTED_ID)
        assert all(st.beliefs[1] is None for st in episodes[0].steps)
        assert {r["model"] for r in trace if r["slot"] == 1} == {"doubled-first"}


# --------------------------------------------------------------------------- checkpoints


@pytest.mark.parametrize("first,second", [("reference", "reference"), ("pooled", "reference")])
def test_a_checkpoint_continues_on_the_reference_backend(first: str, second: str):
    """A checkpoint written after the first batch, loaded into a fresh reference Trainer:
    its Adam states load as saved, and the continued run ends where an uninterrupted one
    does (bit for bit when both halves ran on the reference backend)."""
    saved: list[dict] = []  # copies, as a checkpoint file holds them (not live tensors)
    over = {"train.checkpoint_every": 16, "episodes": 32}
    train(
        short_run("door", "som", first, **over), checkpoint=lambda s: saved.append(copy.deepcopy(s))
    )
    uninterrupted, _ = train(short_run("door", "som", second, **over))
    state = saved[0]
    assert state["episodes_done"] == {"train": 16}
    resumed = Trainer(short_run("door", "som", second, **over))
    resumed.load_state_dict(state)
    assert isinstance(resumed.backend, ReferenceBackend)
    for mine, theirs in zip(resumed.optimizer_state_dicts(), state["optimizers"], strict=True):
        assert mine["param_groups"] == theirs["param_groups"]
        for j, st in theirs["state"].items():
            assert mine["state"][j]["step"] == st["step"]
            assert torch.equal(mine["state"][j]["exp_avg"], st["exp_avg"])
    resumed.run()
    for mine, ref in zip(resumed.agents, uninterrupted.agents, strict=True):
        for (n, p), (_, q) in zip(mine.named_parameters(), ref.named_parameters(), strict=True):
            if first == second:
                assert torch.equal(p, q), n
            else:
                close(p, q, atol=5e-3, rtol=0, msg=n)


def test_an_unknown_backend_is_one_clear_error():
    with pytest.raises(ConfigError, match="train.backend must be 'pooled' or 'reference'"):
        apply_overrides(RunConfig(), ["train.backend=fast"])
