"""SOM's online goal inference (SPEC §1, paper Algorithm 1 lines 13–18).

``infer_other_goal`` takes each iteration's uniform noise ``[num_steps, N, K]``: the tests
draw it and check the iterations against Algorithm 1's definition (``g = softmax((z +
Gumbel(u)) / τ)``, ``π̃ = f(s_other, g, z_self)`` from the saved state, ``z -= lr ·
∂CE(π̃, a)/∂z``) and against goals a hand-built network makes recoverable.
"""

from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F

from somlab.config import InferenceConfig
from somlab.models.inference import advance_other_state, gumbel_softmax, infer_other_goal
from somlab.models.network import LSTMState, PolicyNetwork
from tests.models import single_thread  # noqa: F401 (autouse fixture)

D, K, A, H = 12, 3, 5, 6
LR, TAU = InferenceConfig().lr, InferenceConfig().temperature  # the paper's 0.1 and 1.0


# --------------------------------------------------------------------------- helpers


def random_net(seed: int = 0, goal_dim: int = K, other_dim: int = K) -> PolicyNetwork:
    """An initialised network with noise on every parameter (non-zero biases)."""
    torch.manual_seed(seed)
    net = PolicyNetwork(D, goal_dim, other_dim, A, H)
    gen = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for p in net.parameters():
            p.add_(0.3 * torch.randn(p.shape, generator=gen))
        net.w_in.weight.mul_(2.0)  # make the goal slot matter
        net.policy.weight.mul_(3.0)
    return net


def problem(N: int = 4, seed: int = 0):
    """(obs_other_view, z_self, z_logits, saved_state, actions) with a non-trivial state."""
    gen = torch.Generator().manual_seed(100 + seed)
    obs = (torch.rand(N, D, generator=gen) < 0.3).float()
    z_self = F.one_hot(torch.randint(K, (N,), generator=gen), K).float()
    z = torch.randn(N, K, generator=gen)
    saved = LSTMState(torch.randn(N, H, generator=gen) * 0.5, torch.randn(N, H, generator=gen))
    actions = torch.randint(A, (N,), generator=gen)
    return obs, z_self, z, saved, actions


def draw_noise(seed: int, num_steps: int, N: int) -> torch.Tensor:
    """Uniform noise ``[num_steps, N, K]``, one ``[N, K]`` slice per iteration."""
    return torch.rand((num_steps, N, K), generator=torch.Generator().manual_seed(seed))


def gen(seed: int) -> torch.Generator:
    return torch.Generator().manual_seed(seed)


def goal_driven_net(
    num_goals: int, num_actions: int, hidden: int, obs_dim: int = D
) -> PolicyNetwork:
    """A network whose policy follows its first goal slot: goal k strongly prefers action k.

    Observation, second-slot and recurrent weights are zero; the input and output gates are
    open and the forget gate closed, so ``h_k = σ(5)·tanh(σ(5)·tanh(4·z_a[k]))``; the
    fully connected layers are the identity (ELU is the identity on h >= 0) and the policy
    head maps h_k to action k with gain 6.
    """
    net = PolicyNetwork(obs_dim, num_goals, num_goals, num_actions, hidden)
    with torch.no_grad():
        for p in net.parameters():
            p.zero_()
        net.w_in.bias[:hidden] = 5.0  # i
        net.w_in.bias[hidden : 2 * hidden] = -5.0  # f
        net.w_in.bias[3 * hidden :] = 5.0  # o
        for k in range(num_goals):
            net.w_in.weight[2 * hidden + k, obs_dim + k] = 4.0  # g gate of unit k <- z_a[k]
            net.policy.weight[k, k] = 6.0
        net.fc1.weight.copy_(torch.eye(hidden))
        net.fc2.weight.copy_(torch.eye(hidden))
    return net


# --------------------------------------------------------------------------- gumbel-softmax


def test_gumbel_softmax_matches_formula_and_is_a_distribution():
    logits = torch.randn(6, K, generator=gen(1))
    u = torch.rand((6, K), generator=gen(2))
    expected = F.softmax((logits - torch.log(-torch.log(u))) / 0.5, dim=-1)
    got = gumbel_softmax(logits, u, 0.5)
    assert torch.isfinite(got).all()
    torch.testing.assert_close(got, expected)
    torch.testing.assert_close(got.sum(-1), torch.ones(6))
    assert torch.isfinite(gumbel_softmax(logits, torch.zeros(6, K), 0.5)).all()  # u = 0


# --------------------------------------------------------------------------- (1) recovery


@pytest.mark.parametrize("num_goals,num_actions", [(3, 5), (4, 6), (5, 5)])  # coin/recipe/door
def test_inference_recovers_the_goal_of_a_goal_driven_actor(num_goals: int, num_actions: int):
    net = goal_driven_net(num_goals, num_actions, hidden=num_goals + 1)
    per_goal = 4
    N = num_goals * per_goal
    true_goal = torch.arange(num_goals).repeat_interleave(per_goal)
    z_actor = F.one_hot(true_goal, num_goals).float()
    z_observer = F.one_hot((true_goal + 1) % num_goals, num_goals).float()
    g = gen(0)
    obs = (torch.rand(N, D, generator=g) < 0.3).float()
    actor_state = net.initial_state(N)
    other_state = net.initial_state(N)
    z = torch.full((N, num_goals), 1.0 / num_goals)
    for _ in range(3):
        out, actor_state = net.step(obs, z_actor, z_observer, actor_state)
        actions = torch.multinomial(F.softmax(out.logits, -1), 1, generator=g).squeeze(1)
        noise = torch.rand((10, N, num_goals), generator=g)
        z = infer_other_goal(net, obs, z_observer, z, other_state, actions, noise, LR, TAU)
        other_state = advance_other_state(net, obs, z_observer, z, other_state)
    assert z.argmax(-1).tolist() == true_goal.tolist()


# --------------------------------------------------------------------------- (2) θ untouched


def test_no_gradient_reaches_network_parameters():
    net = random_net()
    before = {n: p.detach().clone() for n, p in net.named_parameters()}
    assert all(p.requires_grad for p in net.parameters())
    obs, z_self, z, saved, actions = problem()
    out = infer_other_goal(net, obs, z_self, z, saved, actions, draw_noise(0, 5, 4), LR, TAU)
    assert all(p.grad is None for p in net.parameters())
    for n, p in net.named_parameters():
        assert torch.equal(p, before[n]), n
    assert not out.requires_grad and out.grad_fn is None
    assert out.shape == (4, K)


def test_inference_under_no_grad_gives_the_same_estimate():
    """play_batch runs under torch.no_grad(); inference must still differentiate w.r.t. z."""
    net = random_net()
    obs, z_self, z, saved, actions = problem()
    noise = draw_noise(0, 3, 4)
    free = infer_other_goal(net, obs, z_self, z, saved, actions, noise, LR, TAU)
    with torch.no_grad():
        ng = infer_other_goal(net, obs, z_self, z, saved, actions, noise, LR, TAU)
    assert torch.isfinite(free).all()
    assert not torch.allclose(free, z)
    torch.testing.assert_close(ng, free)


# --------------------------------------------------------------------------- (3) batching


def test_batched_inference_equals_per_episode_inference():
    net = random_net(1)
    N, steps, seed = 5, 4, 7
    obs, z_self, z, saved, actions = problem(N, seed=1)
    noise = draw_noise(seed, steps, N)
    batched = infer_other_goal(net, obs, z_self, z, saved, actions, noise, LR, TAU)
    for i in range(N):
        row = slice(i, i + 1)
        state = LSTMState(saved.h[row], saved.c[row])
        args = obs[row], z_self[row], z[row], state, actions[row], noise[:, row]
        torch.testing.assert_close(batched[row], infer_other_goal(net, *args, LR, TAU))


def test_rows_are_independent():
    """Changing another episode's inputs leaves a row's estimate unchanged."""
    net = random_net(2)
    obs, z_self, z, saved, actions = problem(4, seed=2)
    noise = draw_noise(3, 5, 4)
    first = infer_other_goal(net, obs, z_self, z, saved, actions, noise, LR, TAU)
    obs2, z2, actions2 = obs.clone(), z.clone(), actions.clone()
    obs2[1:] = 1.0 - obs2[1:]
    z2[1:] += 3.0
    actions2[1:] = (actions2[1:] + 1) % A
    second = infer_other_goal(net, obs2, z_self, z2, saved, actions2, noise, LR, TAU)
    torch.testing.assert_close(second[0], first[0])
    assert not torch.allclose(second[1:], first[1:])


# --------------------------------------------------------------------------- (4) saved state


def test_every_iteration_restarts_from_the_saved_state():
    net = random_net(4)
    obs, z_self, z, saved, actions = problem(4, seed=4)
    k = 6
    noise = draw_noise(5, k, 4)
    together = infer_other_goal(net, obs, z_self, z, saved, actions, noise, LR, TAU)
    # k single iterations, each from the same saved state, with the same noise
    restored = z
    for u in noise:
        restored = infer_other_goal(net, obs, z_self, restored, saved, actions, u[None], LR, TAU)
    torch.testing.assert_close(together, restored, atol=1e-6, rtol=1e-6)
    # counter-example: an implementation that advances the recurrent state every iteration
    advancing, state = z, saved
    for u in noise:
        advancing = infer_other_goal(net, obs, z_self, advancing, state, actions, u[None], LR, TAU)
        state = advance_other_state(net, obs, z_self, advancing, state)
    assert (together - advancing).abs().max() > 1e-3


# --------------------------------------------------------------------------- (5) live mask


def test_live_mask_freezes_rows():
    net = random_net(5)
    obs, z_self, z, saved, actions = problem(4, seed=5)
    live = torch.tensor([1.0, 0.0, 1.0, 0.0])
    noise = draw_noise(6, 5, 4)
    masked = infer_other_goal(net, obs, z_self, z, saved, actions, noise, LR, TAU, live=live)
    unmasked = infer_other_goal(net, obs, z_self, z, saved, actions, noise, LR, TAU)
    assert torch.equal(masked[1], z[1]) and torch.equal(masked[3], z[3])
    torch.testing.assert_close(masked[[0, 2]], unmasked[[0, 2]])
    assert not torch.allclose(unmasked[[1, 3]], z[[1, 3]])


# --------------------------------------------------------------------------- (6) advance


def test_advance_other_state_feeds_the_one_hot_of_the_argmax():
    net = random_net(6)
    obs, z_self, z, saved, _ = problem(5, seed=6)
    z[0] = torch.tensor([0.1, 2.0, -1.0])  # argmax 1
    got = advance_other_state(net, obs, z_self, z, saved)
    onehot = F.one_hot(z.argmax(-1), K).float()
    with torch.no_grad():
        _, expected = net.step(obs, onehot, z_self, saved)
    torch.testing.assert_close(got.h, expected.h)
    torch.testing.assert_close(got.c, expected.c)
    assert not got.h.requires_grad and not got.c.requires_grad
    # only the argmax matters
    rescaled = advance_other_state(net, obs, z_self, 10.0 * onehot - 3.0, saved)
    torch.testing.assert_close(rescaled.h, got.h)
    # feeding the raw estimate or its softmax instead would give another state
    with torch.no_grad():
        _, soft = net.step(obs, F.softmax(z, -1), z_self, saved)
        _, raw = net.step(obs, z, z_self, saved)
    assert (soft.h - got.h).abs().max() > 1e-3
    assert (raw.h - got.h).abs().max() > 1e-3


# --------------------------------------------------------------------------- (7) SGD steps


@pytest.mark.parametrize("temperature", [1.0, 0.5])
def test_each_iteration_is_exactly_minus_lr_grad(temperature: float):
    """From the paper's uniform start, each iteration moves z by -lr times the gradient of
    the summed cross-entropy, taken here by hand through the network's own layers."""
    net = random_net(7)
    obs, z_self, _, saved, actions = problem(4, seed=7)
    z = torch.full((4, K), 1.0 / K)  # the paper's initial estimate
    noise = draw_noise(8, 3, 4)
    for lr in (0.1, 0.35):
        z_lib = infer_other_goal(net, obs, z_self, z, saved, actions, noise, lr, temperature)
        z_ref = z
        for u in noise:
            zz = z_ref.clone().requires_grad_(True)
            g = F.softmax((zz - torch.log(-torch.log(u))) / temperature, dim=-1)
            gates = torch.cat([obs, g, z_self], -1) @ net.w_in.weight.T + net.w_in.bias
            gates = gates + saved.h @ net.w_hh.weight.T + net.w_hh.bias
            i, f, c_in, o = gates.chunk(4, -1)
            c = torch.sigmoid(f) * saved.c + torch.sigmoid(i) * torch.tanh(c_in)
            x = F.elu(net.fc2(F.elu(net.fc1(torch.sigmoid(o) * torch.tanh(c)))))
            loss = F.cross_entropy(net.policy(x), actions, reduction="sum")
            (grad,) = torch.autograd.grad(loss, zz)
            assert grad.abs().max() > 1e-3  # a real gradient
            z_ref = (z_ref - lr * grad).detach()
        torch.testing.assert_close(z_lib, z_ref, atol=1e-6, rtol=1e-5)
    assert all(p.grad is None for p in net.parameters())


def test_zero_iterations_return_the_estimate_unchanged():
    net = random_net(8)
    obs, z_self, z, saved, actions = problem(3, seed=8)
    out = infer_other_goal(net, obs, z_self, z, saved, actions, draw_noise(0, 0, 3), LR, TAU)
    assert torch.equal(out, z)
