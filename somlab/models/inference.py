"""SOM's online goal inference (SPEC §1, paper §3 and Algorithm 1, lines 13–18).

After the other agent ``i`` acts, agent ``j`` runs ``num_steps`` iterations of

    g    = gumbel_softmax(z̃_other)                         (temperature τ)
    π̃    = f(s_other, g, z_self; θ_j)   from the saved recurrent state of f_other
    loss = cross_entropy(π̃, a_i);  z̃_other -= lr · ∂loss/∂z̃_other

and then advances f_other's recurrent state one step with ``onehot(argmax z̃_other)``.
Everything is batched over ``N`` episodes: the loss is a *sum* over rows, so each row's
estimate receives exactly its own gradient. θ_j receives no gradient (``autograd.grad`` is
taken with respect to the estimate only).

Two formulations give the same result: :func:`infer_other_goal` precomputes, once per step,
the contributions of the observation, the own goal and the saved recurrent state to the
LSTM gates (identical for every iteration) and recomputes only the goal slot's;
:func:`infer_other_goal_plain` runs the whole network each iteration. A test checks that
they agree. :func:`somlab.models.pool.infer_and_advance` is the path the trainer takes, for
the rows of several agents at once (stacked weights): the same iterations with the gradient
written out by hand (:func:`somlab.models.kernels.inference_iteration`, checked against
autograd and against these two).
"""

from __future__ import annotations

from collections.abc import Callable

import torch
import torch.nn.functional as F

from somlab.models.network import LSTMState, PolicyNetwork, lstm_update


def gumbel_softmax(
    logits: torch.Tensor, temperature: float, generator: torch.Generator | None = None
) -> torch.Tensor:
    """A differentiable Gumbel-softmax sample (Jang et al. 2016) ``[N, K]`` with explicit RNG."""
    u = torch.rand(logits.shape, generator=generator, device=logits.device)
    gumbel = -torch.log((-torch.log(u.clamp_min(1e-10))).clamp_min(1e-10))
    return F.softmax((logits + gumbel) / temperature, dim=-1)


def sgd_on_estimate(
    z_logits: torch.Tensor,
    actions: torch.Tensor,
    num_steps: int,
    lr: float,
    temperature: float,
    generator: torch.Generator | None,
    policy_logits_fn: Callable[[torch.Tensor], torch.Tensor],
    live: torch.Tensor | None,
) -> torch.Tensor:
    """The iterations of Algorithm 1 (lines 13-18) given ``policy_logits_fn: g [N, K] -> π̃
    logits [N, A]``; every formulation (plain, fast, pooled in :mod:`somlab.models.pool`)
    runs this same loop and differs only in how it computes the logits."""
    z = z_logits.detach().clone()
    for _ in range(num_steps):
        z.requires_grad_(True)
        with torch.enable_grad():
            g = gumbel_softmax(z, temperature, generator)
            logits = policy_logits_fn(g)
            loss = F.cross_entropy(logits, actions, reduction="none")
            if live is not None:
                loss = loss * live
            (grad,) = torch.autograd.grad(loss.sum(), z)
        z = (z - lr * grad).detach()
    return z


def infer_other_goal(
    net: PolicyNetwork,
    obs_other_view: torch.Tensor,
    z_self: torch.Tensor,
    z_logits: torch.Tensor,
    saved_state: LSTMState,
    actions: torch.Tensor,
    num_steps: int = 10,
    lr: float = 0.1,
    temperature: float = 1.0,
    generator: torch.Generator | None = None,
    live: torch.Tensor | None = None,
) -> torch.Tensor:
    """Updated estimate logits ``[N, K]`` after ``num_steps`` SGD iterations (fast path).

    obs_other_view ``[N, D]``: the observation the other had when it chose ``actions``
    ``[N]`` (with the other as "self"); z_self ``[N, K]`` the inferring agent's own goal
    (second goal slot of f_other); z_logits ``[N, K]`` the current estimate; saved_state the
    recurrent state of f_other before this step; live ``[N]`` float mask (0 = frozen row).
    """
    w_obs, w_goal_a, w_goal_b = net.input_blocks()
    with torch.no_grad():
        # Constant over the iterations: observation, own goal, recurrence and bias.
        fixed = (
            obs_other_view @ w_obs.T + z_self @ w_goal_b.T + net.w_in.bias + net.w_hh(saved_state.h)
        )
    w_goal_a_d = w_goal_a.detach()

    def policy_logits(g: torch.Tensor) -> torch.Tensor:
        h = lstm_update(fixed + g @ w_goal_a_d.T, saved_state.c).h
        x = F.elu(
            F.linear(
                F.elu(F.linear(h, net.fc1.weight.detach(), net.fc1.bias.detach())),
                net.fc2.weight.detach(),
                net.fc2.bias.detach(),
            )
        )
        return F.linear(x, net.policy.weight.detach(), net.policy.bias.detach())

    return sgd_on_estimate(
        z_logits, actions, num_steps, lr, temperature, generator, policy_logits, live
    )


def infer_other_goal_plain(
    net: PolicyNetwork,
    obs_other_view,
    z_self,
    z_logits,
    saved_state,
    actions,
    num_steps=10,
    lr=0.1,
    temperature=1.0,
    generator=None,
    live=None,
) -> torch.Tensor:
    """The same procedure, written as Algorithm 1: the full network every iteration."""

    def policy_logits(g: torch.Tensor) -> torch.Tensor:
        out, _ = net.step(obs_other_view, g, z_self, saved_state)
        return out.logits

    return sgd_on_estimate(
        z_logits, actions, num_steps, lr, temperature, generator, policy_logits, live
    )


def advance_other_state(
    net: PolicyNetwork,
    obs_other_view: torch.Tensor,
    z_self: torch.Tensor,
    z_logits: torch.Tensor,
    state: LSTMState,
) -> LSTMState:
    """f_other's recurrent state one step on, fed the one-hot of the updated estimate."""
    with torch.no_grad():
        onehot = F.one_hot(z_logits.argmax(-1), z_logits.shape[-1]).float()
        return net.cell(net.input_gates(obs_other_view, onehot, z_self), state)
