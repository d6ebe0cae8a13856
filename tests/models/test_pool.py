"""The stacked pool (somlab.models.pool) against the per-agent formulation it replaces.

Every vectorised piece is checked against the per-agent modules, on Door's pool of 5 agents
of each kind and on Coin's pair: one network step and unroll (acting logits, values,
predictions, recurrent states), SOM's inference (estimates, the gradient each row's estimate
receives, f_other's next state), whole batches played by ``play_batch`` against the per-agent
loop it used to be, and the learner's update (gradients of the loss, a full update with
Adam, clipping, PPO epochs and minibatches) against ``update_agent`` with one
``torch.optim.Adam`` per agent.
"""

from __future__ import annotations

import copy
import dataclasses

import pytest
import torch
import torch.nn.functional as F

from somlab.config import GameConfig, RunConfig, apply_overrides
from somlab.games import make
from somlab.models import pool
from somlab.models.agents import MODEL_KINDS, Agent
from somlab.models.inference import advance_other_state, infer_other_goal
from somlab.models.network import LSTMState
from somlab.models.pool import group_by_kind, group_rows, stack_agents, stack_parameters
from somlab.models.sparse import sparse_rows
from somlab.rollout import InferenceSettings, Rollout, play_batch
from somlab.train import (
    StackedAdam,
    Trainer,
    actor_critic_loss,
    advantages,
    agent_outputs,
    build_game,
    draw_agent_ids,
    draw_minibatches,
    learner_sequences,
    make_optimizer,
    pool_minibatches,
    pool_outputs,
    pool_sequences,
    update_agent,
    update_pool,
)
from tests.models import single_thread  # noqa: F401 (autouse fixture)
from tests.models.test_inference import reference_inference
from tests.test_rollout import DoorAtTheDoor

H = 16  # small hidden size (Door's is 128; the arithmetic does not depend on it)
ATOL = RTOL = 1e-5


def gen(seed: int) -> torch.Generator:
    return torch.Generator().manual_seed(seed)


def make_agents(kinds: list[str], dims: tuple[int, int, int], seed: int = 0) -> list[Agent]:
    """Agents with noise on every parameter (so that biases and agents differ)."""
    torch.manual_seed(seed)
    D, G, A = dims
    agents = [Agent(k, D, G, A, H) for k in kinds]
    noise = gen(seed + 1)
    with torch.no_grad():
        for agent in agents:
            for p in agent.parameters():
                p.add_(0.3 * torch.randn(p.shape, generator=noise))
    return agents


def game_dims(name: str) -> tuple[int, int, int]:
    g = make(name, batch_size=1)
    return g.obs_dim, g.num_goals, g.num_actions


def random_members(n: int, size: int, seed: int) -> torch.Tensor:
    """Random pool positions for n rows; in a pool of more than 2, position 1 gets no row
    (an agent absent at this step)."""
    m = torch.randint(size, (n,), generator=gen(seed))
    return torch.where(m == 1, torch.zeros_like(m), m) if size > 2 else m


def close(a: torch.Tensor, b: torch.Tensor, **kw) -> None:
    torch.testing.assert_close(a, b, atol=kw.pop("atol", ATOL), rtol=kw.pop("rtol", RTOL), **kw)


# --------------------------------------------------------------------------- rows


def test_group_rows_index_mask_and_round_trip():
    member = torch.tensor([2, 0, 2, 2, 0, 3])
    rg = group_rows(member, 4)
    assert rg.index.shape == rg.mask.shape == (4, 3)  # M = most rows of one member
    assert rg.mask.tolist() == [
        [True, True, False],
        [False, False, False],  # member 1 has no row
        [True, True, True],
        [True, False, False],
    ]
    # each member's rows, in row order
    assert rg.index[rg.mask].tolist() == [1, 4, 0, 2, 3, 5]
    x = torch.arange(6.0)[:, None] * torch.ones(1, 3)
    g = rg.gather(x)
    assert g.shape == (4, 3, 3)
    assert torch.equal(g[2, :, 0], torch.tensor([0.0, 2.0, 3.0]))
    assert torch.equal(rg.scatter(g), x)


def test_group_by_kind():
    dims = game_dims("recipe")
    assert group_by_kind(make_agents(["som"] * 5, dims)) == [[0, 1, 2, 3, 4]]
    assert group_by_kind(make_agents(["som", "nom"], dims)) == [[0], [1]]
    assert group_by_kind(make_agents(["nom", "spp", "nom"], dims)) == [[0, 2], [1]]
    with pytest.raises(ValueError, match="one kind"):
        stack_parameters(make_agents(["som", "nom"], dims))


def test_stack_parameters_layout_and_write_back():
    agents = make_agents(["ipp"] * 3, game_dims("coin"))
    params = stack_parameters(agents)
    for name, p in agents[1].named_parameters():
        stacked = params[name][1]
        assert torch.equal(stacked, p.t() if p.dim() == 2 else p), name
        assert torch.equal(pool.unstack(params[name], 1), p)
    with torch.no_grad():
        for x in params.values():
            x.add_(1.0)
    pool.write_back(params, agents)
    for name, p in agents[2].named_parameters():
        assert torch.equal(p, pool.unstack(params[name], 2)), name


# --------------------------------------------------------------------------- network


def as_input(obs: torch.Tensor, sparse: bool):
    """What the pool reads: the dense rows, or their non-zeros (the fast path)."""
    return sparse_rows(obs) if sparse else obs


@pytest.mark.parametrize("sparse", [False, True])
@pytest.mark.parametrize("game,P", [("door", 5), ("coin", 2)])
@pytest.mark.parametrize("kind", MODEL_KINDS)
def test_step_equals_per_agent_step(kind: str, game: str, P: int, sparse: bool):
    D, G, A = dims = game_dims(game)
    agents = make_agents([kind] * P, dims)
    stack = stack_agents(agents)
    N = 23
    member = random_members(N, P, seed=3)
    rg = group_rows(member, P)
    g = gen(4)
    obs = (torch.rand(N, D, generator=g) < 0.05).float()
    z_a = F.one_hot(torch.randint(G, (N,), generator=g), G).float()
    z_b = F.one_hot(torch.randint(G, (N,), generator=g), G).float()
    state = LSTMState(torch.randn(N, H, generator=g), torch.randn(N, H, generator=g))
    obs_in = as_input(obs, sparse)
    if kind == "spp":  # the opponent network's step, whose hidden state is the policy's z_b
        out, new = pool.step(
            stack.opponent,
            rg.gather(obs_in),
            rg.gather(z_a),
            None,
            LSTMState(rg.gather(state.h), rg.gather(state.c)),
        )
        opp_h = rg.scatter(new.h)
        for i, agent in enumerate(agents):
            rows = member == i
            o, st = agent.opponent_net.step(
                obs[rows], z_a[rows], None, LSTMState(state.h[rows], state.c[rows])
            )
            close(rg.scatter(out.logits)[rows], o.logits)
            close(opp_h[rows], st.h)
        z_b = opp_h
    elif kind in ("nom", "ipp"):
        z_b = None
    out, new = pool.step(
        stack.net,
        rg.gather(obs_in),
        rg.gather(z_a),
        None if z_b is None else rg.gather(z_b),
        LSTMState(rg.gather(state.h), rg.gather(state.c)),
    )
    assert out.logits.shape == (P, rg.index.shape[1], A)
    for i, agent in enumerate(agents):
        rows = member == i
        zb = None if z_b is None else z_b[rows]
        o, st = agent.net.step(obs[rows], z_a[rows], zb, LSTMState(state.h[rows], state.c[rows]))
        close(rg.scatter(out.logits)[rows], o.logits)
        close(rg.scatter(out.value)[rows], o.value)
        close(rg.scatter(new.h)[rows], st.h)
        close(rg.scatter(new.c)[rows], st.c)
        if kind == "ipp":
            close(rg.scatter(out.pred_logits)[rows], o.pred_logits)
        else:
            assert out.pred_logits is None


@pytest.mark.parametrize("sparse", [False, True])
@pytest.mark.parametrize("kind", MODEL_KINDS)
def test_unroll_equals_per_agent_unroll(kind: str, sparse: bool):
    D, G, A = dims = game_dims("door")
    P, T, M = 5, 6, 4
    agents = make_agents([kind] * P, dims, seed=5)
    stack = stack_agents(agents)
    g = gen(6)
    obs = (torch.rand(T, P, M, D, generator=g) < 0.05).float()
    z_a = F.one_hot(torch.randint(G, (T, P, M), generator=g), G).float()
    z_b = F.one_hot(torch.randint(G, (T, P, M), generator=g), G).float()
    obs_in = as_input(obs, sparse)
    if kind == "spp":
        opp, h_opp = pool.unroll(stack.opponent, obs_in, z_a, None)
        z_b = h_opp
    elif kind in ("nom", "ipp"):
        z_b = None
    out, h = pool.unroll(stack.net, obs_in, z_a, z_b)
    assert out.logits.shape == (T, P, M, A) and h.shape == (T, P, M, H)
    for i, agent in enumerate(agents):
        if kind == "spp":
            o_opp, h_ref = agent.opponent_net.unroll(obs[:, i], z_a[:, i], None)
            close(opp.logits[:, i], o_opp.logits)
            close(h_opp[:, i], h_ref)
        o, h_i = agent.net.unroll(obs[:, i], z_a[:, i], None if z_b is None else z_b[:, i])
        close(out.logits[:, i], o.logits)
        close(out.value[:, i], o.value)
        close(h[:, i], h_i)
        if kind == "ipp":
            close(out.pred_logits[:, i], o.pred_logits)


# --------------------------------------------------------------------------- inference


def inference_problem(P: int, N: int, dims: tuple[int, int, int], seed: int):
    D, G, A = dims
    agents = make_agents(["som"] * P, dims, seed=seed)
    with torch.no_grad():  # make the goal slot matter, as in tests/models/test_inference.py
        for a in agents:
            a.net.w_in.weight.mul_(2.0)
            a.net.policy.weight.mul_(3.0)
    g = gen(seed + 10)
    member = random_members(N, P, seed)
    obs = (torch.rand(N, D, generator=g) < 0.05).float()
    z_self = F.one_hot(torch.randint(G, (N,), generator=g), G).float()
    z = torch.randn(N, G, generator=g)
    saved = LSTMState(torch.randn(N, H, generator=g) * 0.5, torch.randn(N, H, generator=g))
    actions = torch.randint(A, (N,), generator=g)
    return agents, member, obs, z_self, z, saved, actions


@pytest.mark.parametrize(
    "game,P,sparse,compiled",
    [
        ("door", 5, False, False),
        ("door", 5, True, False),
        ("coin", 2, False, False),
        ("coin", 2, True, False),
        ("door", 5, True, True),
    ],
)
def test_pool_inference_equals_algorithm_1_per_agent(
    game: str, P: int, sparse: bool, compiled: bool
):
    """Estimates after several iterations and f_other's next state, per agent, with the
    noise of each row (one [N, K] draw per iteration, as the pool draws it); the iteration
    eager and as the compiled kernel (``train.compile``)."""
    dims = game_dims(game)
    N, steps, lr, seed = 21, 4, 0.3, 7
    agents, member, obs, z_self, z, saved, actions = inference_problem(P, N, dims, seed)
    rg = group_rows(member, P)
    z_new, advanced = pool.infer_and_advance(
        stack_agents(agents).net,
        rg,
        as_input(obs, sparse),
        z_self,
        z,
        saved,
        actions,
        steps,
        lr,
        1.0,
        gen(8),
        compiled=compiled,
    )
    g = gen(8)
    noise = [torch.rand((N, dims[1]), generator=g) for _ in range(steps)]
    for i, agent in enumerate(agents):
        rows = member == i
        if not rows.any():
            continue
        st = LSTMState(saved.h[rows], saved.c[rows])
        args = obs[rows], z_self[rows], z[rows], st, actions[rows]
        ref = reference_inference(agent.net, *args, [u[rows] for u in noise], lr)
        close(z_new[rows], ref)
        adv = advance_other_state(agent.net, obs[rows], z_self[rows], z_new[rows], st)
        close(advanced.h[rows], adv.h)
        close(advanced.c[rows], adv.c)


@pytest.mark.parametrize("sparse", [False, True])
@pytest.mark.parametrize("game,P", [("door", 5), ("coin", 2)])
def test_pool_inference_gradient_per_row(game: str, P: int, sparse: bool):
    """One iteration from the paper's uniform start: each row moves by -lr times the gradient
    of its own agent's cross-entropy (autograd through the full per-agent network)."""
    D, G, A = dims = game_dims(game)
    N, lr = 19, 0.1
    agents, member, obs, z_self, _, saved, actions = inference_problem(P, N, dims, seed=9)
    z0 = torch.full((N, G), 1.0 / G)
    live = (torch.arange(N) % 5 != 0).float()  # some frozen rows
    z1, _ = pool.infer_and_advance(
        stack_agents(agents).net,
        group_rows(member, P),
        as_input(obs, sparse),
        z_self,
        z0,
        saved,
        actions,
        1,
        lr,
        1.0,
        gen(10),
        live=live,
    )
    u = torch.rand((N, G), generator=gen(10))
    grad = torch.zeros(N, G)
    for i, agent in enumerate(agents):
        rows = member == i
        zz = z0[rows].clone().requires_grad_(True)
        g = F.softmax(zz - torch.log(-torch.log(u[rows])), dim=-1)
        out, _ = agent.net.step(obs[rows], g, z_self[rows], LSTMState(saved.h[rows], saved.c[rows]))
        loss = F.cross_entropy(out.logits, actions[rows], reduction="none") * live[rows]
        (grad[rows],) = torch.autograd.grad(loss.sum(), zz)
    assert grad.abs().max() > 1e-3  # a real gradient
    close((z0 - z1) / lr, grad, atol=1e-4, rtol=1e-4)
    assert torch.equal(z1[live == 0], z0[live == 0])
    assert all(p.grad is None for a in agents for p in a.parameters())


def test_pool_of_one_equals_the_library_fast_path():
    """P = 1 draws the same noise as infer_other_goal: the same estimate and next state."""
    dims = game_dims("door")
    N = 9
    agents, _, obs, z_self, z, saved, actions = inference_problem(1, N, dims, seed=11)
    rg = group_rows(torch.zeros(N, dtype=torch.long), 1)
    live = (torch.arange(N) % 3 != 0).float()
    z_pool, adv_pool = pool.infer_and_advance(
        stack_agents(agents).net, rg, obs, z_self, z, saved, actions, 5, 0.1, 1.0, gen(12), live
    )
    net = agents[0].net
    z_ref = infer_other_goal(net, obs, z_self, z, saved, actions, 5, 0.1, 1.0, gen(12), live)
    adv_ref = advance_other_state(net, obs, z_self, z_ref, saved)
    close(z_pool, z_ref, atol=1e-6, rtol=1e-6)
    close(adv_pool.h, adv_ref.h, atol=1e-6, rtol=1e-6)


# --------------------------------------------------------------------------- play_batch


@torch.no_grad()
def play_batch_per_agent(game, agents, agent_ids, generator, inference) -> Rollout:
    """The per-agent loop formulation of ``play_batch``: each agent acts on its rows with its
    own ``PolicyNetwork.step``, each SOM observer runs Algorithm 1 on its rows with its own
    network. Random numbers as ``play_batch`` draws them: one multinomial over the batch per
    step, one ``[N, K]`` Gumbel draw per inference iteration over the inferring rows."""
    game.reset()
    B, T, K = game.batch_size, game.max_steps, game.num_goals
    ar = torch.arange(B)
    zeros = torch.zeros(B, 2, H)
    self_h, self_c, other_h, other_c, opp_h, opp_c = (zeros.clone() for _ in range(6))
    z_est = torch.full((B, 2, K), 1.0 / K)
    goal = F.one_hot(game.goals, K).float()
    out_ro = {k: [] for k in ("obs", "actions", "logp", "values", "estimate", "pred")}
    z_other_in = torch.zeros(2, T, B, K)
    for _ in range(T):
        acting = game.acting_agent()
        observer = 1 - acting
        live = ~game.done
        obs = game.observe(acting)
        logits, values = torch.zeros(B, game.num_actions), torch.zeros(B)
        pred = torch.full((B,), -1, dtype=torch.long)
        for index, agent in enumerate(agents):
            rows = (agent_ids[ar, acting] == index).nonzero().squeeze(1)
            if rows.numel() == 0:
                continue
            slot = acting[rows]
            z_b = None
            if agent.kind == "som":
                z_b = F.one_hot(z_est[rows, slot].argmax(-1), K).float()
            elif agent.kind == "tog":
                z_b = goal[rows, 1 - slot]
            elif agent.kind == "spp":
                o, st = agent.opponent_net.step(
                    obs[rows],
                    goal[rows, slot],
                    None,
                    LSTMState(opp_h[rows, slot], opp_c[rows, slot]),
                )
                opp_h[rows, slot], opp_c[rows, slot] = st.h, st.c
                z_b = st.h
                pred[rows] = o.logits.argmax(-1)
            o, st = agent.net.step(
                obs[rows], goal[rows, slot], z_b, LSTMState(self_h[rows, slot], self_c[rows, slot])
            )
            self_h[rows, slot], self_c[rows, slot] = st.h, st.c
            logits[rows], values[rows] = o.logits, o.value
            if o.pred_logits is not None:
                pred[rows] = o.pred_logits.argmax(-1)
            if agent.kind in ("som", "tog"):
                z_other_in[slot, len(out_ro["obs"]), rows] = z_b
        actions = torch.multinomial(F.softmax(logits, -1), 1, generator=generator).squeeze(1)
        estimate = torch.full((B,), -1, dtype=torch.long)
        observer_ids = agent_ids[ar, observer]
        inferring = torch.tensor([agents[int(i)].kind == "som" for i in observer_ids])
        rows_all = inferring.nonzero().squeeze(1)
        if rows_all.numel():
            noise = [
                torch.rand((rows_all.numel(), K), generator=generator)
                for _ in range(inference.num_steps)
            ]
            for index, agent in enumerate(agents):
                mine = observer_ids[rows_all] == index
                rows = rows_all[mine]
                if agent.kind != "som" or rows.numel() == 0:
                    continue
                slot = observer[rows]
                saved = LSTMState(other_h[rows, slot], other_c[rows, slot])
                args = obs[rows], goal[rows, slot], z_est[rows, slot], saved, actions[rows]
                with torch.enable_grad():
                    z_new = reference_inference(
                        agent.net, *args, [u[mine] for u in noise], inference.lr
                    )
                keep = live[rows, None]
                z_new = torch.where(keep, z_new, z_est[rows, slot])
                z_est[rows, slot] = z_new
                adv = advance_other_state(agent.net, obs[rows], goal[rows, slot], z_new, saved)
                other_h[rows, slot] = torch.where(keep, adv.h, saved.h)
                other_c[rows, slot] = torch.where(keep, adv.c, saved.c)
                estimate[rows] = z_new.argmax(-1)
        out_ro["obs"].append(obs)
        out_ro["actions"].append(actions)
        out_ro["logp"].append(F.log_softmax(logits, -1).gather(1, actions[:, None]).squeeze(1))
        out_ro["values"].append(values)
        out_ro["estimate"].append(estimate)
        out_ro["pred"].append(pred)
        game.step(actions)
    result = {k: torch.stack(v) for k, v in out_ro.items()}
    result["z_other_in"] = z_other_in
    return result


CASES = [("door", [k] * 5) for k in MODEL_KINDS] + [
    ("coin", ["som", "som"]),
    ("coin", ["spp", "spp"]),
    ("recipe", ["som", "nom"]),  # two kinds: one group each
    ("recipe", ["ipp", "som"]),
]


@pytest.mark.parametrize("game_name,kinds", CASES, ids=[f"{g}-{k[0]}-{k[-1]}" for g, k in CASES])
def test_play_batch_equals_the_per_agent_loop(game_name: str, kinds: list[str]):
    B = 16
    settings = InferenceSettings(num_steps=3, lr=0.5, temperature=1.0)
    agents = make_agents(kinds, game_dims(game_name), seed=13)

    def fresh_game():
        if game_name == "door":
            return DoorAtTheDoor(B, seed=14)
        return make(game_name, batch_size=B, seed=14)

    if game_name == "door":
        config = RunConfig(game="door", game_options=GameConfig(door_pool_size=5))
        ids = draw_agent_ids(config, B, gen(15), torch.device("cpu"))
    else:
        ids = torch.tensor([0, 1]).expand(B, 2).contiguous()
    ro = play_batch(fresh_game(), agents, ids, gen(16), settings)
    ref = play_batch_per_agent(fresh_game(), agents, ids, gen(16), settings)
    if game_name == "door":
        assert not ro.step_valid.all()  # early ends: frozen estimates are exercised
    assert torch.equal(ro.dense_obs(), ref["obs"])
    assert torch.equal(ro.actions, ref["actions"])
    close(ro.logp, ref["logp"])
    close(ro.values, ref["values"])
    if "som" in kinds:
        assert torch.equal(ro.estimate, ref["estimate"])
        assert len(set(ro.estimate[ro.estimate >= 0].tolist())) > 1
    for s, z in ro.z_other_in.items():
        assert torch.equal(z, ref["z_other_in"][s])
    target = torch.full_like(ro.actions, -1)
    target[:-1] = torch.where(ro.step_valid[1:], ro.actions[1:], -1)
    scored = (target >= 0) & (ref["pred"] >= 0)
    expected = torch.where(scored, (ref["pred"] == target).float(), float("nan"))
    torch.testing.assert_close(ro.pred_correct, expected, equal_nan=True, rtol=0, atol=0)
    assert scored.any() == any(k in ("ipp", "spp") for k in kinds)


# --------------------------------------------------------------------------- update


def tiny_config(game: str, model: str, **over) -> RunConfig:
    base = {
        "train.batch_size": 8,
        "train.ppo_minibatches": 3,
        "train.ppo_epochs": 2,
        "net.hidden_size": H,
    }
    base.update(over)
    return apply_overrides(RunConfig(game=game, model=model), base)


def rollout_for(game_name: str, agents: list[Agent], B: int, seed: int) -> Rollout:
    game = (
        DoorAtTheDoor(B, seed=seed)
        if game_name == "door"
        else make(game_name, batch_size=B, seed=seed)
    )
    if game_name == "door":
        config = RunConfig(game="door", game_options=GameConfig(door_pool_size=len(agents)))
        ids = draw_agent_ids(config, B, gen(seed), torch.device("cpu"))
    else:
        ids = torch.tensor([0, 1]).expand(B, 2).contiguous()
    return play_batch(game, agents, ids, gen(seed + 1), InferenceSettings(num_steps=2))


def as_double(ro: Rollout) -> Rollout:
    out = copy.copy(ro)
    for name in ("obs", "logp", "values", "rewards"):
        if getattr(ro, name) is not None:
            setattr(out, name, getattr(ro, name).double())
    out.z_other_in = {s: z.double() for s, z in ro.z_other_in.items()}
    if ro.obs_rows is not None:
        out.obs_rows = dataclasses.replace(ro.obs_rows, val=ro.obs_rows.val.double())
    return out


@pytest.mark.parametrize("game,P", [("door", 5), ("coin", 2)])
@pytest.mark.parametrize("kind", MODEL_KINDS)
def test_pool_loss_gradient_equals_each_agents_own(kind: str, game: str, P: int):
    """The pooled loss's term p is agent p's loss (masked means per agent), and agent p's
    slice of the stacked gradient is the gradient of its own loss."""
    config = tiny_config(game, kind, **{"net.spp_detach_opponent": kind != "spp"})
    agents = make_agents([kind] * P, game_dims(game), seed=17)
    ro = rollout_for(game, agents, B=12, seed=18)
    seq, counts = pool_sequences(ro, list(range(P)), game_dims(game)[1])
    params = stack_parameters(agents, requires_grad=True)
    stacked = pool.stacked_agent(kind, params, agents[0].net.obs_dim, agents[0].net.goal_dim)
    adv, returns = advantages(seq, config, dim=(0, 2))
    out, aux = pool_outputs(stacked, seq, config.net.spp_detach_opponent)
    loss, terms = actor_critic_loss(out, aux, seq, adv, returns, config, dim=(0, 2))
    loss.sum().backward()
    for i, agent in enumerate(agents):
        own = learner_sequences(ro, i, game_dims(game)[1])
        assert own.actions.shape[1] == counts[i]
        a_adv, a_ret = advantages(own, config)
        a_out, a_aux = agent_outputs(agent, own, config.net.spp_detach_opponent)
        a_loss, a_terms = actor_critic_loss(a_out, a_aux, own, a_adv, a_ret, config)
        close(loss[i], a_loss)
        assert set(terms) == set(a_terms)
        for k in terms:
            close(terms[k][i], a_terms[k])
        agent.zero_grad(set_to_none=True)
        a_loss.backward()
        for name, p in agent.named_parameters():
            if p.grad is None:
                assert params[name].grad is None or not params[name].grad[i].any(), name
                continue
            close(pool.unstack(params[name].grad, i), p.grad, msg=name)


def loop_update(agents, optimizers, ro, config, generator):
    """The trainer's update before pooling: update_agent per learner, in learner order."""
    stats: dict[str, float] = {}
    for i, (agent, opt) in enumerate(zip(agents, optimizers, strict=True)):
        seq = learner_sequences(ro, i, agents[0].num_goals)
        if seq is None:
            continue
        for k, v in update_agent(agent, opt, seq, config, generator).items():
            stats[k] = stats.get(k, 0.0) + v / len(agents)
    return stats


def pooled_update(agents, optimizer, ro, config, generator):
    """Trainer._learn's pooled update for one group (all agents of one kind)."""
    counts = torch.bincount(ro.agent_ids.flatten(), minlength=len(agents)).tolist()
    plans = [
        draw_minibatches(n, config, generator, torch.device("cpu")) if n else [] for n in counts
    ]
    seq, _ = pool_sequences(ro, list(range(len(agents))), agents[0].num_goals)
    terms = update_pool(agents, optimizer, seq, pool_minibatches(plans), config)
    played = torch.tensor([n > 0 for n in counts])
    return {k: v[played].sum().item() / len(agents) for k, v in terms.items()}, counts


UPDATE_CASES = [("door", k, 5, 12) for k in MODEL_KINDS] + [
    ("door", "som", 5, 3),  # agents without episodes, and with fewer minibatches than others
    ("door", "spp", 5, 3),
    ("coin", "som", 2, 8),
    ("coin", "ipp", 2, 8),
]


@pytest.mark.parametrize("algorithm", ["ppo", "a2c"])
@pytest.mark.parametrize(
    "game,kind,P,B", UPDATE_CASES, ids=[f"{g}-{k}-B{b}" for g, k, _, b in UPDATE_CASES]
)
def test_full_update_equals_update_agent_with_one_adam_each(game, kind, P, B, algorithm):
    """Two batches' updates (PPO epochs and minibatches, per-agent clipping, Adam) in float64:
    parameters, Adam states, loss stats and the generator's state agree with the per-agent
    loop; the minibatches are the very same draws."""
    config = tiny_config(
        game,
        kind,
        **{"train.algorithm": algorithm, "train.max_grad_norm": 0.05, "train.weight_decay": 1e-3},
    )
    agents = make_agents([kind] * P, game_dims(game), seed=19)
    rollouts = [as_double(rollout_for(game, agents, B, seed=s)) for s in (20, 21)]
    loop_agents = [copy.deepcopy(a).double() for a in agents]
    pool_agents = [copy.deepcopy(a).double() for a in agents]
    optimizers = [make_optimizer(a, config) for a in loop_agents]
    stacked_adam = StackedAdam(P, config)
    g_loop, g_pool = gen(22), gen(22)
    for ro in rollouts:
        stats_loop = loop_update(loop_agents, optimizers, ro, config, g_loop)
        stats_pool, counts = pooled_update(pool_agents, stacked_adam, ro, config, g_pool)
        assert set(stats_pool) == set(stats_loop)
        for k in stats_loop:
            assert stats_pool[k] == pytest.approx(stats_loop[k], rel=1e-9, abs=1e-12), k
    if B == 3:
        assert 0 in counts and len(set(counts)) > 2  # the uneven case is exercised
    assert torch.equal(g_loop.get_state(), g_pool.get_state())
    for i, (mine, ref) in enumerate(zip(pool_agents, loop_agents, strict=True)):
        for (name, p), (_, q) in zip(mine.named_parameters(), ref.named_parameters(), strict=True):
            close(p, q, atol=1e-10, rtol=1e-9, msg=f"agent {i} {name}")
        ours, theirs = stacked_adam.agent_state_dict(i, mine), optimizers[i].state_dict()
        assert ours["param_groups"] == theirs["param_groups"]
        assert set(ours["state"]) == set(theirs["state"])
        for j, st in theirs["state"].items():
            assert ours["state"][j]["step"] == st["step"]
            for key in ("exp_avg", "exp_avg_sq"):
                close(ours["state"][j][key], st[key], atol=1e-12, rtol=1e-9)


# --------------------------------------------------------------------------- Adam


def test_stacked_adam_is_torch_adam_per_agent_with_skips():
    """torch.optim.Adam per agent (its fused kernel: bit for bit), including agents that sit
    out steps (their parameters, moments and step counts untouched) and L2 weight decay."""
    config = tiny_config("coin", "nom", **{"train.weight_decay": 0.01, "train.lr": 0.01})
    agents = make_agents(["nom"] * 3, game_dims("coin"), seed=23)
    refs = [copy.deepcopy(a) for a in agents]
    opts = [make_optimizer(a, config) for a in refs]
    for opt in opts:
        opt.param_groups[0]["fused"] = True
    adam = StackedAdam(3, config)
    params = stack_parameters(agents, requires_grad=True)
    g = gen(24)
    for active in [(True, True, True), (True, False, True), (False, False, True), (True,) * 3]:
        grads = {n: torch.randn(p.shape, generator=g) for n, p in params.items()}
        for n, p in params.items():
            p.grad = grads[n].clone()
        adam.step(params, active)
        for i, (ref, opt) in enumerate(zip(refs, opts, strict=True)):
            if not active[i]:
                continue
            for n, p in ref.named_parameters():
                p.grad = pool.unstack(grads[n], i)
            opt.step()
    pool.write_back(params, agents)
    assert adam.steps == [3, 2, 4]
    for mine, ref in zip(agents, refs, strict=True):
        for (n, p), (_, q) in zip(mine.named_parameters(), ref.named_parameters(), strict=True):
            assert torch.equal(p, q), n
    # the checkpoint format is torch.optim.Adam's, and it loads back
    for i, opt in enumerate(opts):
        ours, theirs = adam.agent_state_dict(i, agents[i]), opt.state_dict()
        assert ours["param_groups"] == [dict(theirs["param_groups"][0], fused=None)]
        for j, st in theirs["state"].items():
            assert ours["state"][j]["step"] == st["step"]
            assert torch.equal(ours["state"][j]["exp_avg"], st["exp_avg"])
            assert torch.equal(ours["state"][j]["exp_avg_sq"], st["exp_avg_sq"])
    loaded = StackedAdam(3, config)
    for i, opt in enumerate(opts):
        loaded.load_agent_state_dict(i, agents[i], opt.state_dict())
    assert loaded.steps == adam.steps
    for n in adam.exp_avg:
        assert torch.equal(loaded.exp_avg[n], adam.exp_avg[n])
        assert torch.equal(loaded.exp_avg_sq[n], adam.exp_avg_sq[n])


# --------------------------------------------------------------------------- trainer


TRAINER_CASES = [
    ("door", "som", "off"),
    ("door", "spp", "off"),
    ("coin", "ipp", "off"),
    ("recipe", "som", "off"),
    ("door", "som", "on"),
]


@pytest.mark.parametrize("game,kind,compile", TRAINER_CASES)
def test_trainer_learn_equals_the_per_agent_loop(game: str, kind: str, compile: str):
    """Trainer._learn (pooled) against the loop it replaced, on the trainer's own agents,
    config (defaults but small) and generator, float32; its kernels eager and compiled
    (``train.compile``). Recipe: SOM against NOM, two kinds, so two pools of one."""
    over = {
        "train.batch_size": 16,
        "train.ppo_minibatches": 4,
        "inference.num_steps": 2,
        "train.compile": compile,
    }
    if game == "recipe":
        over |= {"opponent": "nom", "train.recipe_pretrain_episodes": 0}
    config = tiny_config(game, kind, **over)
    trainer = Trainer(config)
    assert len(trainer.learners) == (2 if game == "recipe" else 1)
    played = build_game(config, gen(25))  # the trainer's game (egocentric frame)
    ids = draw_agent_ids(config, played.batch_size, gen(26), torch.device("cpu"))
    ro = play_batch(played, trainer.agents, ids, gen(27), trainer.inference)
    loop_agents = copy.deepcopy(trainer.agents)
    optimizers = [make_optimizer(a, config) for a in loop_agents]
    generator = torch.Generator()
    generator.set_state(trainer.generator.get_state())
    stats_loop = loop_update(loop_agents, optimizers, ro, config, generator)
    stats_pool = trainer._learn(ro, played.num_goals)
    assert set(stats_pool) == set(stats_loop)
    for k in stats_loop:
        assert stats_pool[k] == pytest.approx(stats_loop[k], rel=1e-4, abs=1e-6), k
    assert torch.equal(generator.get_state(), trainer.generator.get_state())
    for mine, ref in zip(trainer.agents, loop_agents, strict=True):
        for (n, p), (_, q) in zip(mine.named_parameters(), ref.named_parameters(), strict=True):
            if n.endswith("w_in.weight"):
                # The observation's weights see the base rows' sums minus the residual's
                # (the loop: the dense product); where a feature's gradient nearly cancels,
                # Adam's normalised step turns float32 rounding into a visible difference:
                # allow it for a few elements in 10^4 (float64: tested to 1e-9 above).
                close(p, q, msg=n, atol=1e-4)
                assert ((p - q).abs() > ATOL + RTOL * q.abs()).float().mean() < 1e-4, n
            else:
                close(p, q, msg=n)
    # the checkpoint keeps torch.optim.Adam's per-agent format
    for ours, opt in zip(trainer.state_dict()["optimizers"], optimizers, strict=True):
        theirs = opt.state_dict()
        assert ours["param_groups"] == theirs["param_groups"]
        assert set(ours["state"]) == set(theirs["state"])


@pytest.mark.parametrize("used", [(True, True, True), (True, False, True), (False, True, False)])
def test_heads_product_equals_one_linear_layer_per_head(used: tuple[bool, ...]):
    """``_Heads`` (all output layers in one product) gives each head's ``x @ w + b`` and
    the gradients of x, w and b in float64; a head whose output is unused gets None, as its
    own layer would."""
    P, n, Hd = 3, 7, 5
    g = gen(40)
    x = torch.randn(P, n, Hd, generator=g, dtype=torch.float64, requires_grad=True)
    params = []
    for k in (4, 1, 4):
        params += [
            torch.randn(P, Hd, k, generator=g, dtype=torch.float64, requires_grad=True),
            torch.randn(P, 1, k, generator=g, dtype=torch.float64, requires_grad=True),
        ]
    outs = pool._Heads.apply(x, *params)
    refs = [torch.baddbmm(params[2 * i + 1], x, params[2 * i]) for i in range(3)]
    for o, r in zip(outs, refs, strict=True):
        torch.testing.assert_close(o, r, rtol=0, atol=1e-12)
    ups = [torch.randn(r.shape, generator=g, dtype=torch.float64) for r in refs]
    loss = sum((o * u).sum() for o, u, on in zip(outs, ups, used, strict=True) if on)
    ref = sum((r * u).sum() for r, u, on in zip(refs, ups, used, strict=True) if on)
    inputs = [x, *params]
    got = torch.autograd.grad(loss, inputs, allow_unused=True)
    want = torch.autograd.grad(ref, inputs, allow_unused=True)
    for a, b in zip(got, want, strict=True):
        if b is None:
            assert a is None
        else:
            torch.testing.assert_close(a, b, rtol=0, atol=1e-12)
    assert sum(a is None for a in got) == 2 * used.count(False)
    assert torch.autograd.gradcheck(lambda x, *p: pool._Heads.apply(x, *p), (x, *params))
