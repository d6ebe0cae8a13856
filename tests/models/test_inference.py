"""SOM's online goal inference (SPEC §1, paper Algorithm 1 lines 13–18).

The reference below is Algorithm 1 written out for one episode with explicit uniform noise:
``g = softmax((z + Gumbel(u)) / τ)``, ``π̃ = f(s_other, g, z_self)`` from the saved state,
``z -= lr · ∂CE(π̃, a)/∂z``. The library draws its noise as ``torch.rand([N, K])`` from the
given generator once per iteration, so the same noise is reproduced here from the same seed.
"""

from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F

from somlab.models.inference import (
    advance_other_state,
    gumbel_softmax,
    infer_other_goal,
    infer_other_goal_plain,
)
from somlab.models.network import LSTMState, PolicyNetwork
from tests.models import single_thread  # noqa: F401 (autouse fixture)

D, K, A, H = 12, 3, 5, 6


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


def draw_noise(seed: int, num_steps: int, N: int) -> list[torch.Tensor]:
    gen = torch.Generator().manual_seed(seed)
    return [torch.rand((N, K), generator=gen) for _ in range(num_steps)]


def reference_inference(net, obs, z_self, z, saved, actions, noise, lr=0.1, temperature=1.0):
    """Algorithm 1 for the rows given, full network every iteration, per-row CE summed."""
    z = z.detach().clone()
    for u in noise:
        zz = z.clone().requires_grad_(True)
        g = F.softmax((zz - torch.log(-torch.log(u))) / temperature, dim=-1)
        out, _ = net.step(obs, g, z_self, saved)
        loss = F.cross_entropy(out.logits, actions, reduction="sum")
        (grad,) = torch.autograd.grad(loss, zz)
        z = (z - lr * grad).detach()
    return z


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
    got = gumbel_softmax(logits, 0.5, gen(2))
    assert torch.isfinite(got).all()
    torch.testing.assert_close(got, expected)
    torch.testing.assert_close(got.sum(-1), torch.ones(6))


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
        z = infer_other_goal(net, obs, z_observer, z, other_state, actions, 10, 0.1, 1.0, g)
        other_state = advance_other_state(net, obs, z_observer, z, other_state)
    assert z.argmax(-1).tolist() == true_goal.tolist()


# --------------------------------------------------------------------------- (2) θ untouched


@pytest.mark.parametrize("fn", [infer_other_goal, infer_other_goal_plain])
def test_no_gradient_reaches_network_parameters(fn):
    net = random_net()
    before = {n: p.detach().clone() for n, p in net.named_parameters()}
    assert all(p.requires_grad for p in net.parameters())
    obs, z_self, z, saved, actions = problem()
    out = fn(net, obs, z_self, z, saved, actions, num_steps=5, generator=gen(0))
    assert all(p.grad is None for p in net.parameters())
    for n, p in net.named_parameters():
        assert torch.equal(p, before[n]), n
    assert not out.requires_grad and out.grad_fn is None
    assert out.shape == (4, K)


@pytest.mark.parametrize("fn", [infer_other_goal, infer_other_goal_plain])
def test_inference_under_no_grad_gives_the_same_estimate(fn):
    """play_batch runs under torch.no_grad(); inference must still differentiate w.r.t. z."""
    net = random_net()
    obs, z_self, z, saved, actions = problem()
    free = fn(net, obs, z_self, z, saved, actions, num_steps=3, generator=gen(0))
    with torch.no_grad():
        ng = fn(net, obs, z_self, z, saved, actions, num_steps=3, generator=gen(0))
    assert torch.isfinite(free).all()
    assert not torch.allclose(free, z)
    torch.testing.assert_close(ng, free)


# --------------------------------------------------------------------------- (3) batching


@pytest.mark.parametrize("fn", [infer_other_goal, infer_other_goal_plain])
def test_batched_inference_equals_per_episode_inference(fn):
    net = random_net(1)
    N, steps, seed = 5, 4, 7
    obs, z_self, z, saved, actions = problem(N, seed=1)
    batched = fn(net, obs, z_self, z, saved, actions, num_steps=steps, generator=gen(seed))
    noise = draw_noise(seed, steps, N)
    for i in range(N):
        row = slice(i, i + 1)
        ref = reference_inference(
            net,
            obs[row],
            z_self[row],
            z[row],
            LSTMState(saved.h[row], saved.c[row]),
            actions[row],
            [u[row] for u in noise],
        )
        torch.testing.assert_close(batched[row], ref, atol=1e-5, rtol=1e-5)


def test_rows_are_independent():
    """Changing another episode's inputs leaves a row's estimate unchanged."""
    net = random_net(2)
    obs, z_self, z, saved, actions = problem(4, seed=2)
    first = infer_other_goal(net, obs, z_self, z, saved, actions, 5, generator=gen(3))
    obs2, z2, actions2 = obs.clone(), z.clone(), actions.clone()
    obs2[1:] = 1.0 - obs2[1:]
    z2[1:] += 3.0
    actions2[1:] = (actions2[1:] + 1) % A
    second = infer_other_goal(net, obs2, z_self, z2, saved, actions2, 5, generator=gen(3))
    torch.testing.assert_close(second[0], first[0])
    assert not torch.allclose(second[1:], first[1:])


# --------------------------------------------------------------------------- (4) fast == plain


def test_fast_path_equals_plain_path_estimates_and_gradients():
    net = random_net(3)
    obs, z_self, z, saved, actions = problem(6, seed=3)
    lr = 0.1
    fast = [z]
    plain = [z]
    for k in range(1, 11):
        fast.append(infer_other_goal(net, obs, z_self, z, saved, actions, k, lr, 1.0, gen(11)))
        plain.append(
            infer_other_goal_plain(net, obs, z_self, z, saved, actions, k, lr, 1.0, gen(11))
        )
    for k in (1, 5, 10):
        torch.testing.assert_close(fast[k], plain[k], atol=1e-5, rtol=1e-5)
    # iteration i's gradient is (z_{i-1} - z_i) / lr (the first i-1 draws are shared)
    for i in range(1, 11):
        g_fast = (fast[i - 1] - fast[i]) / lr
        g_plain = (plain[i - 1] - plain[i]) / lr
        assert g_plain.abs().max() > 1e-3  # a real gradient
        torch.testing.assert_close(g_fast, g_plain, atol=1e-4, rtol=1e-4)
    ref = reference_inference(net, obs, z_self, z, saved, actions, draw_noise(11, 10, 6), lr)
    torch.testing.assert_close(fast[10], ref, atol=1e-5, rtol=1e-5)


# --------------------------------------------------------------------------- (5) saved state


@pytest.mark.parametrize("fn", [infer_other_goal, infer_other_goal_plain])
def test_every_iteration_restarts_from_the_saved_state(fn):
    net = random_net(4)
    obs, z_self, z, saved, actions = problem(4, seed=4)
    k = 6
    together = fn(net, obs, z_self, z, saved, actions, k, 0.1, 1.0, gen(5))
    # k single iterations, each from the same saved state, sharing one noise stream
    g = gen(5)
    restored = z
    for _ in range(k):
        restored = fn(net, obs, z_self, restored, saved, actions, 1, 0.1, 1.0, g)
    torch.testing.assert_close(together, restored, atol=1e-6, rtol=1e-6)
    # counter-example: an implementation that advances the recurrent state every iteration
    g = gen(5)
    advancing, state = z, saved
    for _ in range(k):
        advancing = fn(net, obs, z_self, advancing, state, actions, 1, 0.1, 1.0, g)
        state = advance_other_state(net, obs, z_self, advancing, state)
    assert (together - advancing).abs().max() > 1e-3


# --------------------------------------------------------------------------- (6) live mask


@pytest.mark.parametrize("fn", [infer_other_goal, infer_other_goal_plain])
def test_live_mask_freezes_rows(fn):
    net = random_net(5)
    obs, z_self, z, saved, actions = problem(4, seed=5)
    live = torch.tensor([1.0, 0.0, 1.0, 0.0])
    masked = fn(net, obs, z_self, z, saved, actions, 5, generator=gen(6), live=live)
    unmasked = fn(net, obs, z_self, z, saved, actions, 5, generator=gen(6))
    assert torch.equal(masked[1], z[1]) and torch.equal(masked[3], z[3])
    torch.testing.assert_close(masked[[0, 2]], unmasked[[0, 2]])
    assert not torch.allclose(unmasked[[1, 3]], z[[1, 3]])


# --------------------------------------------------------------------------- (7) advance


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


# --------------------------------------------------------------------------- (8) one SGD step


@pytest.mark.parametrize("fn", [infer_other_goal, infer_other_goal_plain])
def test_one_iteration_from_uniform_start_is_exactly_minus_lr_grad(fn):
    net = random_net(7)
    obs, z_self, _, saved, actions = problem(4, seed=7)
    z0 = torch.full((4, K), 1.0 / K)  # the paper's initial estimate
    # the gradient by hand: autograd through the plain formulation with the same noise
    u = draw_noise(8, 1, 4)[0]
    zz = z0.clone().requires_grad_(True)
    g = F.softmax(zz - torch.log(-torch.log(u)), dim=-1)
    out, _ = net.step(obs, g, z_self, saved)
    F.cross_entropy(out.logits, actions, reduction="sum").backward()
    grad = zz.grad
    assert grad.abs().max() > 1e-3
    for lr in (0.1, 0.35):
        z1 = fn(net, obs, z_self, z0, saved, actions, 1, lr, 1.0, gen(8))
        torch.testing.assert_close(z1, z0 - lr * grad, atol=1e-6, rtol=1e-5)
    net.zero_grad(set_to_none=True)


def test_zero_iterations_return_the_estimate_unchanged():
    net = random_net(8)
    obs, z_self, z, saved, actions = problem(3, seed=8)
    out = infer_other_goal(net, obs, z_self, z, saved, actions, 0, generator=gen(0))
    assert torch.equal(out, z)
