"""The stacked pool (somlab.models.pool) piece by piece against the per-agent modules.

On Door's pool of 5 agents of each kind and on Coin's pair: one network step and unroll
(acting logits, values, predictions, recurrent states), SOM's inference (estimates, the
gradient each row's estimate receives, f_other's next state) against
``infer_other_goal``, the pooled loss and its gradient against each agent's own, and
``StackedAdam`` against ``torch.optim.Adam``. Whole batches and updates of the two backends
are compared through their interface in tests/test_backends.py.
"""

from __future__ import annotations

import copy

import pytest
import torch
import torch.nn.functional as F

from somlab.backend import make_optimizer
from somlab.backend.records import InferenceSettings, Rollout, learner_sequences
from somlab.config import GameConfig, RunConfig, apply_overrides
from somlab.factories import draw_agent_ids
from somlab.games import make
from somlab.learner import pool_outputs, pool_sequences
from somlab.losses import actor_critic_loss, advantages
from somlab.models import pool
from somlab.models.agents import MODEL_KINDS, Agent
from somlab.models.inference import advance_other_state, infer_other_goal
from somlab.models.network import LSTMState
from somlab.models.pool import group_by_kind, group_rows, stack_agents, stack_parameters
from somlab.models.sparse import sparse_rows
from somlab.optim import StackedAdam
from somlab.reference import agent_outputs
from somlab.rollout import play_batch
from tests.models import single_thread  # noqa: F401 (autouse fixture)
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
    noise = torch.rand((steps, N, dims[1]), generator=gen(8))
    for i, agent in enumerate(agents):
        rows = member == i
        if not rows.any():
            continue
        st = LSTMState(saved.h[rows], saved.c[rows])
        args = obs[rows], z_self[rows], z[rows], st, actions[rows], noise[:, rows], lr, 1.0
        ref = infer_other_goal(agent.net, *args)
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


def test_pool_of_one_equals_the_readable_inference():
    """P = 1, with the noise the pool draws: the estimate and next state of infer_other_goal."""
    dims = game_dims("door")
    N = 9
    agents, _, obs, z_self, z, saved, actions = inference_problem(1, N, dims, seed=11)
    rg = group_rows(torch.zeros(N, dtype=torch.long), 1)
    live = (torch.arange(N) % 3 != 0).float()
    z_pool, adv_pool = pool.infer_and_advance(
        stack_agents(agents).net, rg, obs, z_self, z, saved, actions, 5, 0.1, 1.0, gen(12), live
    )
    net = agents[0].net
    noise = torch.rand((5, N, dims[1]), generator=gen(12))
    z_ref = infer_other_goal(net, obs, z_self, z, saved, actions, noise, 0.1, 1.0, live)
    adv_ref = advance_other_state(net, obs, z_self, z_ref, saved)
    close(z_pool, z_ref, atol=1e-6, rtol=1e-6)
    close(adv_pool.h, adv_ref.h, atol=1e-6, rtol=1e-6)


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
    return play_batch(game, agents, ids, gen(seed + 1), InferenceSettings.of(num_steps=2))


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
        assert set(ours["state"]) == set(theirs["state"])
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


NO_DYNAMO = """
import sys
from somlab.config import RunConfig, apply_overrides
from somlab.train import Trainer
config = apply_overrides(RunConfig(game="coin", model="som", episodes=16), {
    "train.batch_size": 8, "train.checkpoint_every": 8, "train.compile": "off",
    "train.backend": "pooled"})
states = []
trainer = Trainer(config, checkpoint=states.append)
trainer.run()
Trainer(config).load_state_dict(states[-1])
print("torch._dynamo" in sys.modules, len(states))
"""


def test_pooled_training_and_its_checkpoints_never_import_dynamo():
    """A torch optimiser imports torch._dynamo when it is made (~2 s of CPU per process);
    the pooled backend trains, writes and loads its Adam states without one."""
    import subprocess
    import sys

    done = subprocess.run(
        [sys.executable, "-c", NO_DYNAMO], capture_output=True, text=True, timeout=300
    )
    assert done.returncode == 0, done.stderr[-2000:]
    assert done.stdout.split() == ["False", "2"]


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
