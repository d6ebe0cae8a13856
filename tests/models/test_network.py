"""PolicyNetwork / Agent (SPEC §1–2): shapes, initialisation, unroll vs step, gradient flow."""

from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F

from somlab.backend.records import Sequences
from somlab.games import make
from somlab.losses import action_prediction_loss
from somlab.models.agents import MODEL_KINDS, Agent
from somlab.models.network import LSTMState, PolicyNetwork
from somlab.reference import agent_outputs
from tests.models import single_thread  # noqa: F401 (autouse fixture)

GAMES = ("coin", "recipe", "door")
H = 8  # tiny hidden size


def dims(game: str) -> tuple[int, int, int]:
    g = make(game, batch_size=1)
    return g.obs_dim, g.num_goals, g.num_actions


def perturb(module: torch.nn.Module, seed: int = 0, scale: float = 0.3) -> None:
    """Adds noise to every parameter so biases are non-zero (init makes them zero)."""
    gen = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for p in module.parameters():
            p.add_(scale * torch.randn(p.shape, generator=gen))


def random_sequences(T: int, N: int, D: int, G: int, A: int, seed: int = 0) -> Sequences:
    gen = torch.Generator().manual_seed(seed)
    goals = torch.randint(G, (N,), generator=gen)
    others = torch.randint(G, (N,), generator=gen)
    return Sequences(
        obs=(torch.rand(T, N, D, generator=gen) < 0.1).float(),
        z_self=F.one_hot(goals, G).float()[None].expand(T, -1, -1),
        z_other=F.one_hot(others, G).float()[None].expand(T, -1, -1),
        actions=torch.randint(A, (T, N), generator=gen),
        logp=torch.zeros(T, N),
        values=torch.zeros(T, N),
        rewards=torch.randn(T, N, generator=gen),
        valid=torch.ones(T, N, dtype=torch.bool),
        pred_target=torch.randint(A, (T, N), generator=gen),
    )


# --------------------------------------------------------------------------- shapes


@pytest.mark.parametrize("game", GAMES)
@pytest.mark.parametrize("kind", MODEL_KINDS)
def test_step_and_unroll_shapes(kind: str, game: str):
    D, G, A = dims(game)
    agent = Agent(kind, D, G, A, H)
    expected_other = {"som": G, "tog": G, "nom": 0, "ipp": 0, "spp": H}[kind]
    assert agent.net.other_dim == expected_other
    assert agent.net.w_in.in_features == D + G + expected_other
    assert (agent.net.predict is not None) == (kind == "ipp")
    assert (agent.opponent_net is not None) == (kind == "spp")
    assert agent.predicts_actions == (kind in ("ipp", "spp"))

    N, T = 3, 4
    seq = random_sequences(T, N, D, G, A)
    # one step
    state = agent.net.initial_state(N)
    z_b = None
    if kind in ("som", "tog"):
        z_b = seq.z_other[0]
    elif kind == "spp":
        opp_out, opp_state = agent.opponent_net.step(
            seq.obs[0], seq.z_self[0], None, agent.opponent_net.initial_state(N)
        )
        assert opp_out.logits.shape == (N, A)
        assert opp_state.h.shape == opp_state.c.shape == (N, H)
        z_b = opp_state.h
    out, new = agent.net.step(seq.obs[0], seq.z_self[0], z_b, state)
    assert out.logits.shape == (N, A)
    assert out.value.shape == (N,)
    assert new.h.shape == new.c.shape == (N, H)
    if kind == "ipp":
        assert out.pred_logits.shape == (N, A)
    else:
        assert out.pred_logits is None
    # whole sequences, as the learner runs them
    out, aux = agent_outputs(agent, seq)
    assert out.logits.shape == (T, N, A)
    assert out.value.shape == (T, N)
    if kind in ("ipp", "spp"):
        assert aux.shape == (T, N, A)
    else:
        assert aux is None


def test_unknown_kind_rejected():
    with pytest.raises(ValueError, match="unknown model kind"):
        Agent("xyz", 10, 3, 5, H)


# --------------------------------------------------------------------------- initialisation


@pytest.mark.parametrize("kind", MODEL_KINDS)
def test_semi_orthogonal_weights_and_zero_biases(kind: str):
    D, G, A = dims("coin")
    agent = Agent(kind, D, G, A, 16)
    names = []
    for name, p in agent.named_parameters():
        names.append(name)
        if name.endswith("bias"):
            assert torch.count_nonzero(p) == 0, name
            continue
        rows, cols = p.shape
        gram = p @ p.T if rows <= cols else p.T @ p  # the smaller side is orthonormal
        torch.testing.assert_close(gram, torch.eye(min(rows, cols)), atol=1e-5, rtol=0, msg=name)
    assert "net.w_in.weight" in names and "net.w_hh.weight" in names


def test_cell_is_pytorch_lstm_cell():
    """Gate order (i, f, g, o) as in torch.nn.LSTMCell."""
    net = PolicyNetwork(6, 3, 3, 5, H)
    perturb(net)
    ref = torch.nn.LSTMCell(12, H)
    with torch.no_grad():
        ref.weight_ih.copy_(net.w_in.weight)
        ref.bias_ih.copy_(net.w_in.bias)
        ref.weight_hh.copy_(net.w_hh.weight)
        ref.bias_hh.copy_(net.w_hh.bias)
    x = torch.randn(4, 12)
    h0, c0 = torch.randn(4, H), torch.randn(4, H)
    new = net.cell(net.w_in(x), LSTMState(h0, c0))
    h_ref, c_ref = ref(x, (h0, c0))
    torch.testing.assert_close(new.h, h_ref)
    torch.testing.assert_close(new.c, c_ref)


# --------------------------------------------------------------------------- unroll


@pytest.mark.parametrize("kind", MODEL_KINDS)
def test_unroll_equals_loop_of_step(kind: str):
    D, G, A = 20, 3, 5
    agent = Agent(kind, D, G, A, H)
    perturb(agent)
    T, N = 5, 3
    seq = random_sequences(T, N, D, G, A, seed=1)
    net = agent.net
    z_b_seq = {"som": seq.z_other, "tog": seq.z_other}.get(kind)
    if kind == "spp":
        _, z_b_seq = agent.opponent_net.unroll(seq.obs, seq.z_self, None)
        # the opponent's own unroll must also be a loop of its steps
        st = agent.opponent_net.initial_state(N)
        for t in range(T):
            _, st = agent.opponent_net.step(seq.obs[t], seq.z_self[t], None, st)
            torch.testing.assert_close(z_b_seq[t], st.h)
    out, hs = net.unroll(seq.obs, seq.z_self, z_b_seq)
    state = net.initial_state(N)
    for t in range(T):
        zb = None if z_b_seq is None else z_b_seq[t]
        o, state = net.step(seq.obs[t], seq.z_self[t], zb, state)
        torch.testing.assert_close(out.logits[t], o.logits)
        torch.testing.assert_close(out.value[t], o.value)
        torch.testing.assert_close(hs[t], state.h)
        if kind == "ipp":
            torch.testing.assert_close(out.pred_logits[t], o.pred_logits)


# --------------------------------------------------------------------------- gradients


def _pv_loss(agent: Agent, seq: Sequences, detach: bool = True) -> torch.Tensor:
    out, _ = agent_outputs(agent, seq, detach_opponent=detach)
    logp = F.log_softmax(out.logits, -1).gather(-1, seq.actions[..., None]).squeeze(-1)
    return -(seq.rewards * logp).mean() + 0.5 * ((out.value - seq.rewards) ** 2).mean()


def _has_grad(p: torch.nn.Parameter) -> bool:
    return p.grad is not None and bool(p.grad.abs().sum() > 0)


def _grads(module: torch.nn.Module) -> dict[str, bool]:
    return {n: _has_grad(p) for n, p in module.named_parameters()}


def _tiny_agent_and_batch(kind: str, seed: int) -> tuple[Agent, Sequences]:
    """A fresh agent of ``kind`` (D, G, A = 20, 3, 5) and random sequences for it
    (T = 3, N = 4), so each gradient test starts from its own untouched parameters."""
    D, G, A = 20, 3, 5
    return Agent(kind, D, G, A, H), random_sequences(3, 4, D, G, A, seed=seed)


def _after_policy_value_loss(kind: str, seed: int, detach: bool = True) -> Agent:
    """The agent of :func:`_tiny_agent_and_batch` after ``backward`` of :func:`_pv_loss`."""
    agent, seq = _tiny_agent_and_batch(kind, seed)
    _pv_loss(agent, seq, detach=detach).backward()
    return agent


def _after_cross_entropy(kind: str, seed: int) -> Agent:
    """The agent of :func:`_tiny_agent_and_batch` after ``backward`` of the action-prediction
    cross-entropy alone (no policy or value loss)."""
    agent, seq = _tiny_agent_and_batch(kind, seed)
    _, aux = agent_outputs(agent, seq)
    action_prediction_loss(aux, seq.pred_target)[0].backward()
    return agent


@pytest.mark.parametrize("kind", MODEL_KINDS)
def test_policy_value_loss_reaches_every_policy_parameter(kind: str):
    agent = _after_policy_value_loss(kind, seed=2)
    got = _grads(agent.net)
    expected = {n: not n.startswith("predict.") for n in got}
    assert got == expected
    if kind == "spp":  # detached by default: no policy gradient into the opponent network
        assert all(p.grad is None for p in agent.opponent_net.parameters())


def test_ipp_predict_head_trained_by_its_cross_entropy_only():
    agent = _after_cross_entropy("ipp", seed=3)
    got = _grads(agent.net)
    # the CE reaches the predict head and the shared trunk, not the policy / value heads
    assert got == {n: not n.startswith(("policy.", "value.")) for n in got}


def test_spp_opponent_net_trained_by_cross_entropy_only():
    agent = _after_cross_entropy("spp", seed=4)
    got = _grads(agent.opponent_net)
    # its value head is unused; everything on the path to its policy logits is trained
    assert got == {n: not n.startswith("value.") for n in got}
    assert all(p.grad is None for p in agent.net.parameters())


def test_spp_without_detach_policy_loss_reaches_opponent_lstm():
    agent = _after_policy_value_loss("spp", seed=5, detach=False)
    got = _grads(agent.opponent_net)
    # the policy net sees the opponent's LSTM hidden state, so only the LSTM is reached
    assert got == {n: n.startswith(("w_in.", "w_hh.")) for n in got}
