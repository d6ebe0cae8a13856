"""Exact goal inference (``inference.method = "exact"``) against a plain loop, and its two backends.

The posterior over the other's K goals that both backends keep is checked against a plain
per-episode loop that runs the agent's own policy network once per candidate goal over
the other's moves and sums the log-probabilities of its actions (float64, to 1e-10): the
pooled step (:func:`somlab.models.pool.goal_log_likelihoods`, every episode and candidate
of several agents in one batched step; dense and sparse observations) and the readable one
(:func:`somlab.models.inference.goal_log_likelihoods`, per agent, per candidate). Whole
batches then go through both backends (the same actions, estimates and policy inputs, and
the posterior the reference records after every step equals the plain loop's over the
played batch), and short Trainer runs on Coin, Recipe and Door agree. The default
(``"sgd"``) is left as it was: tests/test_backends.py pins its runs to digests.
"""

from __future__ import annotations

import copy
import dataclasses
import math

import pytest
import torch
import torch.nn.functional as F

from somlab.backend.records import InferenceSettings, Rollout, StepRecord, initial_estimate
from somlab.config import ConfigError, GameConfig, RunConfig, apply_overrides
from somlab.factories import draw_agent_ids
from somlab.games import make
from somlab.learner import PooledBackend
from somlab.models import pool
from somlab.models.agents import Agent
from somlab.models.inference import goal_log_likelihoods, update_log_posterior
from somlab.models.network import LSTMState
from somlab.models.pool import group_rows, stack_agents
from somlab.models.sparse import sparse_rows
from somlab.reference import ReferenceBackend
from somlab.reference import play_batch as reference_play_batch
from somlab.rollout import exact_estimates
from tests.models import single_thread  # noqa: F401 (autouse fixture)
from tests.models.test_pool import make_agents as noisy_agents
from tests.test_backends import short_run as backend_run
from tests.test_backends import train
from tests.test_rollout import DoorAtTheDoor

H = 16
EXACT = InferenceSettings.of(method="exact")


def gen(seed: int) -> torch.Generator:
    return torch.Generator().manual_seed(seed)


def game_dims(name: str) -> tuple[int, int, int]:
    g = make(name, batch_size=1)
    return g.obs_dim, g.num_goals, g.num_actions


def make_agents(kinds: list[str], dims: tuple[int, int, int], seed: int = 0) -> list[Agent]:
    """test_pool's noisy agents, with the goal inputs and policy scaled up so that the
    candidate goal changes the action distribution (a posterior far from flat)."""
    agents = noisy_agents(kinds, dims, seed)
    with torch.no_grad():
        for agent in agents:
            agent.net.w_in.weight.mul_(2.0)
            agent.net.policy.weight.mul_(3.0)
    return agents


# --------------------------------------------------------------------------- the plain loop


def plain_posterior(
    net, obs: torch.Tensor, z_self: torch.Tensor, actions: torch.Tensor, K: int
) -> torch.Tensor:
    """One episode's posterior over the other's goal after each of its ``T`` observed moves
    ``[T, K]``: for each candidate goal k, the own network run alone over the moves (from a
    zero state, fed ``onehot(k)`` and the own goal ``z_self`` ``[K]``), the log-probability
    of each observed action summed; uniform prior. ``obs`` ``[T, D]`` is the other's view,
    ``actions`` ``[T]``."""
    log_lik = torch.zeros(len(actions), K, dtype=obs.dtype)
    for k in range(K):
        goal = F.one_hot(torch.tensor([k]), K).to(obs.dtype)
        state = net.initial_state(1)
        total = torch.zeros((), dtype=obs.dtype)
        for t in range(len(actions)):
            out, state = net.step(obs[t : t + 1], goal, z_self[None], state)
            total = total + F.log_softmax(out.logits[0], -1)[actions[t]]
            log_lik[t, k] = total
    return F.softmax(log_lik, dim=-1)


# --------------------------------------------------------------------------- one step, batched


def sequence_problem(P: int, N: int, T: int, dims: tuple[int, int, int], seed: int):
    """P agents (float64), N episodes spread over them (in a pool of more than 2, agent 1
    plays none), T observed moves each: few-hot views, own goals, actions."""
    D, G, A = dims
    agents = [a.double() for a in make_agents(["som"] * P, dims, seed)]
    g = gen(seed + 10)
    member = torch.randint(P, (N,), generator=g)
    if P > 2:
        member = torch.where(member == 1, torch.zeros_like(member), member)
    obs = (torch.rand(T, N, D, generator=g) < 0.05).double()
    z_self = F.one_hot(torch.randint(G, (N,), generator=g), G).double()
    actions = torch.randint(A, (T, N), generator=g)
    return agents, member, obs, z_self, actions


def batched_posteriors(backend: str, agents, member, obs, z_self, actions, sparse: bool):
    """``[T, N, K]`` posteriors after each move, through one backend's inference step."""
    T, N = actions.shape
    K = z_self.shape[1]
    log_post = initial_estimate(N, K, EXACT, "cpu")[:, 0].double()
    states = LSTMState(torch.zeros(N, K, H).double(), torch.zeros(N, K, H).double())
    out = []
    if backend == "pooled":
        stack = stack_agents(agents).net
        rg = group_rows(member, len(agents))
    for t in range(T):
        if backend == "pooled":
            view = sparse_rows(obs[t]) if sparse else obs[t]
            log_lik, states = pool.goal_log_likelihoods(stack, rg, view, z_self, states, actions[t])
        else:  # per agent, on its rows
            log_lik = torch.zeros(N, K, dtype=torch.float64)
            h, c = states.h.clone(), states.c.clone()
            for i, agent in enumerate(agents):
                rows = member == i
                st = LSTMState(states.h[rows], states.c[rows])
                ll, new = goal_log_likelihoods(
                    agent.net, obs[t, rows], z_self[rows], st, actions[t, rows]
                )
                log_lik[rows], h[rows], c[rows] = ll, new.h, new.c
            states = LSTMState(h, c)
        log_post = update_log_posterior(log_post, log_lik)
        out.append(log_post.exp())
    return torch.stack(out)


@pytest.mark.parametrize(
    "backend,game,P,sparse",
    [
        ("pooled", "door", 5, False),
        ("pooled", "door", 5, True),
        ("pooled", "coin", 2, True),
        ("pooled", "recipe", 1, False),
        ("reference", "door", 5, False),
        ("reference", "coin", 2, False),
    ],
)
def test_the_posterior_is_the_plain_loops(backend: str, game: str, P: int, sparse: bool):
    dims = game_dims(game)
    K = dims[1]
    agents, member, obs, z_self, actions = sequence_problem(P, N=11, T=6, dims=dims, seed=3)
    got = batched_posteriors(backend, agents, member, obs, z_self, actions, sparse)
    for n in range(len(member)):
        net = agents[int(member[n])].net
        want = plain_posterior(net, obs[:, n], z_self[n], actions[:, n], K)
        torch.testing.assert_close(got[:, n], want, atol=1e-10, rtol=1e-10)
    assert got[-1].max(-1).values.mean() > 2 / K  # far from flat: the goal matters
    assert len(set(got[-1].argmax(-1).tolist())) > 1


# --------------------------------------------------------------------------- whole batches

PLAY_CASES = [
    ("door", ["som"] * 5),
    ("coin", ["som", "som"]),
    ("recipe", ["som", "nom"]),  # two kinds: two pools of one
    ("recipe", ["ipp", "som"]),
]


def fresh_game(name: str, B: int, seed: int = 14):
    """A new game of ``name``; Door starts at the door, so random play ends many episodes
    early (finished episodes must keep their posterior)."""
    return DoorAtTheDoor(B, seed=seed) if name == "door" else make(name, batch_size=B, seed=seed)


def both(agents, config: RunConfig):
    copies = [[copy.deepcopy(a) for a in agents] for _ in range(2)]
    return PooledBackend(copies[0], config), ReferenceBackend(copies[1], config)


@pytest.mark.parametrize(
    "game_name,kinds", PLAY_CASES, ids=[f"{g}-{k[0]}-{k[-1]}" for g, k in PLAY_CASES]
)
def test_both_backends_play_the_same_exact_batch(game_name: str, kinds: list[str]):
    B = 16
    agents = make_agents(kinds, game_dims(game_name), seed=13)
    config = RunConfig(game=game_name, game_options=GameConfig(door_pool_size=5))
    ids = draw_agent_ids(config, B, gen(15), torch.device("cpu"))
    pooled, reference = both(agents, config)
    ro = pooled.play(fresh_game(game_name, B), ids, gen(16), EXACT)
    ref = reference.play(fresh_game(game_name, B), ids, gen(16), EXACT)
    if game_name == "door":
        assert not ro.step_valid.all()  # early ends: frozen posteriors are exercised
    for name in ("acting", "actions", "rewards", "step_valid", "goals", "estimate"):
        assert torch.equal(getattr(ro, name), getattr(ref, name)), name
    torch.testing.assert_close(ro.logp, ref.logp, atol=1e-5, rtol=1e-5)
    assert len(set(ro.estimate[ro.estimate >= 0].tolist())) > 1  # estimates that vary
    assert ro.z_other_in.keys() == ref.z_other_in.keys()
    for s, z in ro.z_other_in.items():
        assert torch.equal(z, ref.z_other_in[s])
    # the method switched: SGD's estimates from the same seed are not these
    sgd = pooled.play(fresh_game(game_name, B), ids, gen(16), InferenceSettings.of(num_steps=3))
    assert not torch.equal(sgd.estimate, ro.estimate)


@pytest.mark.parametrize("game_name,kinds", [("door", ["som"] * 5), ("coin", ["som", "som"])])
def test_the_recorded_posterior_is_the_plain_loops_over_the_batch(game_name, kinds):
    """The reference's estimate after every step of a played batch (float32), against
    :func:`plain_posterior` on that episode's record: the other's views and actions on the
    other's live turns; unchanged on the observer's own turns and after the episode ends."""
    B = 12
    agents = make_agents(kinds, game_dims(game_name), seed=21)
    K = game_dims(game_name)[1]
    config = RunConfig(game=game_name, game_options=GameConfig(door_pool_size=5))
    ids = draw_agent_ids(config, B, gen(22), torch.device("cpu"))
    records: list[torch.Tensor] = []

    def recorder(rec: StepRecord) -> None:
        records.append(F.softmax(rec.estimate_logits, -1))

    game = fresh_game(game_name, B, seed=23)
    ro = reference_play_batch(game, agents, ids, gen(24), EXACT, recorder=recorder)
    posterior = torch.stack(records)  # [T, B, 2, K]
    checked = 0
    for b in range(B):
        for o in (0, 1):
            seen = ((ro.acting[:, b] != o) & ro.step_valid[:, b]).nonzero().squeeze(1)
            want = torch.full((len(ro.acting), K), 1.0 / K)
            if len(seen):
                net = agents[int(ids[b, o])].net
                z_self = F.one_hot(ro.goals[b, o], K).float()
                after = plain_posterior(net, ro.obs[seen, b], z_self, ro.actions[seen, b], K)
                for j, t in enumerate(seen.tolist()):
                    want[t:] = after[j]
            torch.testing.assert_close(posterior[:, b, o], want, atol=2e-5, rtol=2e-5)
            checked += len(seen)
    assert checked > B


@pytest.mark.parametrize(
    "game_name,kinds", PLAY_CASES[:3], ids=[f"{g}-{k[0]}-{k[-1]}" for g, k in PLAY_CASES[:3]]
)
def test_exact_estimates_replay_the_exact_method_on_a_played_batch(game_name, kinds):
    """Scored after the fact, the exact posterior of a batch played by exact inference is
    the one it played with; on a batch played by SGD, it is the per-episode plain loop's
    over that batch's views and actions."""
    B = 12
    agents = make_agents(kinds, game_dims(game_name), seed=31)
    K = game_dims(game_name)[1]
    config = RunConfig(game=game_name, game_options=GameConfig(door_pool_size=5))
    ids = draw_agent_ids(config, B, gen(32), torch.device("cpu"))
    pooled = PooledBackend(agents, config)
    game = fresh_game(game_name, B, seed=33)
    ro = pooled.play(game, ids, gen(34), EXACT)
    assert torch.equal(exact_estimates(ro, agents, K), ro.estimate)

    sgd = pooled.play(fresh_game(game_name, B, seed=35), ids, gen(36), InferenceSettings.of())
    scored = exact_estimates(sgd, agents, K)
    assert not torch.equal(scored, sgd.estimate)
    obs = sgd.dense_obs()
    for b in range(B):
        for o in (0, 1):
            seen = ((sgd.acting[:, b] != o) & sgd.step_valid[:, b]).nonzero().squeeze(1)
            if agents[int(ids[b, o])].kind != "som" or not len(seen):
                continue
            z_self = F.one_hot(sgd.goals[b, o], K).float()
            net = agents[int(ids[b, o])].net
            after = plain_posterior(net, obs[seen, b], z_self, sgd.actions[seen, b], K)
            assert scored[seen, b].tolist() == after.argmax(-1).tolist()


def test_distinct_goals_never_estimate_the_own_goal():
    B = 8
    agents = make_agents(["som", "som"], game_dims("coin"), seed=41)
    config = RunConfig(game="coin")
    ids = draw_agent_ids(config, B, gen(42), torch.device("cpu"))
    game = fresh_game("coin", B, seed=43)
    ro = PooledBackend(agents, config).play(game, ids, gen(44), InferenceSettings.of())
    est = exact_estimates(ro, agents, 3, distinct_goals=True)
    observer = 1 - ro.acting
    own = ro.goals.gather(1, observer.T).T  # [T, B] the observer's own goal
    assert (est >= 0).all() and (est != own).all()


def test_initial_estimate_is_flat_and_picks_the_first_goal():
    for settings in (InferenceSettings.of(), EXACT):
        z = initial_estimate(3, 4, settings, "cpu")
        assert z.shape == (3, 2, 4)
        torch.testing.assert_close(F.softmax(z, -1), torch.full((3, 2, 4), 0.25))
        assert (z.argmax(-1) == 0).all()
    assert initial_estimate(1, 4, EXACT, "cpu")[0, 0, 0] == pytest.approx(-math.log(4))


def as_double(ro: Rollout) -> Rollout:
    out = copy.copy(ro)
    for name in ("logp", "values", "rewards"):
        setattr(out, name, getattr(ro, name).double())
    out.z_other_in = {s: z.double() for s, z in ro.z_other_in.items()}
    out.obs_rows = dataclasses.replace(ro.obs_rows, val=ro.obs_rows.val.double())
    return out


def test_both_backends_learn_the_same_from_exact_batches():
    """Two updates on Door's pool of 5 from batches played with exact inference (float64):
    the same loss terms, parameters and Adam moments."""
    config = apply_overrides(
        RunConfig(game="door", model="som"),
        {
            "train.batch_size": 12,
            "train.ppo_minibatches": 3,
            "train.ppo_epochs": 2,
            "net.hidden_size": H,
            "inference.method": "exact",
            "train.compile": "off",
        },
    )
    agents = make_agents(["som"] * 5, game_dims("door"), seed=19)
    player = PooledBackend([copy.deepcopy(a) for a in agents], config)
    ids = draw_agent_ids(config, 12, gen(20), torch.device("cpu"))
    rollouts = [
        as_double(player.play(fresh_game("door", 12, seed), ids, gen(seed), EXACT))
        for seed in (21, 22)
    ]
    copies = [[copy.deepcopy(a).double() for a in agents] for _ in range(2)]
    pooled, reference = PooledBackend(copies[0], config), ReferenceBackend(copies[1], config)
    g_pooled, g_reference = gen(23), gen(23)
    for ro in rollouts:
        ours = pooled.learn(ro, game_dims("door")[1], g_pooled)
        theirs = reference.learn(ro, game_dims("door")[1], g_reference)
        assert set(ours) == set(theirs)
        for k, v in theirs.items():
            assert ours[k] == pytest.approx(v, rel=1e-9, abs=1e-12), k
    for mine, ref in zip(pooled.agents, reference.agents, strict=True):
        for (n, p), (_, q) in zip(mine.named_parameters(), ref.named_parameters(), strict=True):
            torch.testing.assert_close(p, q, atol=1e-10, rtol=1e-9, msg=n)
    for ours, theirs in zip(
        pooled.optimizer_state_dicts(), reference.optimizer_state_dicts(), strict=True
    ):
        for j, st in theirs["state"].items():
            for key in ("exp_avg", "exp_avg_sq"):
                torch.testing.assert_close(ours["state"][j][key], st[key], atol=1e-12, rtol=1e-9)


# --------------------------------------------------------------------------- trainer


def short_run(game: str, backend: str, **over) -> RunConfig:
    """tests/test_backends.py's short SOM run, with exact inference."""
    return backend_run(game, "som", backend, **{"inference.method": "exact", **over})


def assert_same_points(ours: list, theirs: list) -> None:
    """Two Trainers' logged points (tests/test_backends.py's ``train``): the same steps and,
    at each, the same metrics within float32 rounding of the updates before it."""
    assert [s for s, _ in ours] == [s for s, _ in theirs]
    for (step, mine), (_, ref) in zip(ours, theirs, strict=True):
        assert set(mine) == set(ref), step
        for k, v in ref.items():
            assert mine[k] == pytest.approx(v, rel=1e-4, abs=1e-5, nan_ok=True), (step, k)


@pytest.mark.parametrize(
    "game,over",
    [("coin", {}), ("recipe", {"train.recipe_pretrain_episodes": 32}), ("door", {})],
    ids=["coin", "recipe", "door"],
)
def test_trainers_give_the_same_exact_run(game: str, over: dict):
    """Two batches of SOM with exact inference on each backend (float32): the same logged
    points, SOM's inference metrics among them, and the same parameters.

    Two, not three as in tests/test_backends.py: the estimate is the argmax of a sum of
    log-likelihoods, and once two updates' float32 rounding has moved the weights apart
    (~1e-4 in the log-probabilities) a near tie between two goals can go either way on one
    backend and the other (it does in Door's third batch here: one episode of 16); the
    float64 tests above are where the two are checked to be the same computation."""
    over = {"episodes": 32, **over}
    pooled, h_pooled = train(short_run(game, "pooled", **over))
    reference, h_reference = train(short_run(game, "reference", **over))
    assert pooled.inference.exact and reference.inference.exact
    assert_same_points(h_pooled, h_reference)
    som_points = [m for _, m in h_pooled if "som/inference_acc" in m]
    assert len(som_points) >= 2
    assert all(0 <= m["som/inference_acc"] <= 1 for m in som_points)
    for mine, ref in zip(pooled.agents, reference.agents, strict=True):
        for (n, p), (_, q) in zip(mine.named_parameters(), ref.named_parameters(), strict=True):
            # as in tests/test_backends.py: float32 rounding through Adam's normalised step
            far = (p - q).abs() > 1e-4 + 1e-4 * q.abs()
            assert far.float().mean() < 1e-3, n
            torch.testing.assert_close(p, q, atol=5e-3, rtol=0, msg=n)


# --------------------------------------------------------------------------- config


def test_the_method_is_a_validated_config_field():
    assert RunConfig().inference.method == "sgd"
    config = apply_overrides(RunConfig(), ["inference.method=exact"])
    assert config.inference.method == "exact"
    assert config.flat()["inference.method"] == "exact"
    assert InferenceSettings.from_config(config).exact
    assert not InferenceSettings.from_config(RunConfig()).exact
    assert RunConfig.from_dict(config.to_dict()).inference.method == "exact"
    with pytest.raises(ConfigError, match="inference.method must be 'sgd' or 'exact', got 'bayes'"):
        apply_overrides(RunConfig(), ["inference.method=bayes"])
    with pytest.raises(ConfigError, match="inference.method"):
        apply_overrides(RunConfig(), {"inference.method": 1})
