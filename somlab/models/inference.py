"""SOM's online goal inference (SPEC §1, paper §3 and Algorithm 1, lines 13–18).

After the other agent ``i`` acts, agent ``j`` runs ``num_steps`` iterations of

    g    = gumbel_softmax(z̃_other)                         (temperature τ)
    π̃    = f(s_other, g, z_self; θ_j)   from the saved recurrent state of f_other
    loss = cross_entropy(π̃, a_i);  z̃_other -= lr · ∂loss/∂z̃_other

and then advances f_other's recurrent state one step with ``onehot(argmax z̃_other)``.
Everything is batched over ``N`` episodes: the loss is a *sum* over rows, so each row's
estimate receives exactly its own gradient. θ_j receives no gradient (``autograd.grad`` is
taken with respect to the estimate only).

This is the readable form, the one the reference backend runs (:mod:`somlab.reference`):
the whole network each iteration, autograd for the gradient. The pooled backend runs the
same iterations for the rows of several agents at once, with the parts of the gates that
do not change between iterations computed once and the gradient written out by hand
(:func:`somlab.models.pool.infer_and_advance`, :mod:`somlab.models.kernels`); the tests
check the two against each other.

The Gumbel noise is given, not drawn: ``uniforms`` ``[num_steps, N, K]``, one ``[N, K]``
slice per iteration, so that a caller can hand each agent its rows of one draw.

**Exact inference** (``inference.method = "exact"``, not the paper's): with K goals (3 to
5) the question SGD approximates can be answered exactly. Agent j keeps one ``f_other``
recurrent state per candidate goal k, advanced with ``onehot(k)``, and the sum over the
other's actions so far of

    log π̃_k(a_i) = log f(s_other, onehot(k), z_self; θ_j)[a_i]    (from candidate k's state)

so that ``log_softmax`` of the sums is the posterior over the other's goal under "the
other acts as I would with goal k", uniform prior (:func:`goal_log_likelihoods`,
:func:`update_log_posterior`). The estimate kept is that log-posterior; the policy is fed
``onehot(argmax)`` of it, as SOM's, and the metrics read its argmax, as SOM's. It draws no
random numbers. The pooled twin is :func:`somlab.models.pool.goal_log_likelihoods`.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

from somlab.models.network import LSTMState, PolicyNetwork


def gumbel_softmax(logits: torch.Tensor, uniform: torch.Tensor, temperature: float) -> torch.Tensor:
    """A differentiable Gumbel-softmax sample (Jang et al. 2016) ``[N, K]`` from uniform
    noise ``[N, K]`` in (0, 1): ``softmax((logits - log(-log u)) / τ)``."""
    gumbel = -torch.log((-torch.log(uniform.clamp_min(1e-10))).clamp_min(1e-10))
    return F.softmax((logits + gumbel) / temperature, dim=-1)


def infer_other_goal(
    net: PolicyNetwork,
    obs_other_view: torch.Tensor,
    z_self: torch.Tensor,
    z_logits: torch.Tensor,
    saved_state: LSTMState,
    actions: torch.Tensor,
    uniforms: torch.Tensor,
    lr: float,
    temperature: float,
    live: torch.Tensor | None = None,
) -> torch.Tensor:
    """The estimate logits ``[N, K]`` after one SGD iteration per slice of ``uniforms``.

    obs_other_view ``[N, D]``: the observation the other had when it chose ``actions``
    ``[N]`` (with the other as "self"); z_self ``[N, K]`` the inferring agent's own goal
    (second goal slot of f_other); z_logits ``[N, K]`` the current estimate; saved_state the
    recurrent state of f_other before this step, the same for every iteration; uniforms
    ``[num_steps, N, K]`` each iteration's noise; lr and temperature SGD's step and the
    Gumbel-softmax τ (a run's :class:`~somlab.config.InferenceConfig`: paper 0.1 and 1.0);
    live ``[N]`` float mask (0 = frozen row).
    Works under ``torch.no_grad()`` too (the acting loop's): the gradient is enabled here.
    """
    z = z_logits.detach().clone()
    for uniform in uniforms:
        z.requires_grad_(True)
        with torch.enable_grad():
            g = gumbel_softmax(z, uniform, temperature)
            out, _ = net.step(obs_other_view, g, z_self, saved_state)
            loss = F.cross_entropy(out.logits, actions, reduction="none")
            if live is not None:
                loss = loss * live
            (grad,) = torch.autograd.grad(loss.sum(), z)
        z = (z - lr * grad).detach()
    return z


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


def goal_log_likelihoods(
    net: PolicyNetwork,
    obs_other_view: torch.Tensor,
    z_self: torch.Tensor,
    states: LSTMState,
    actions: torch.Tensor,
) -> tuple[torch.Tensor, LSTMState]:
    """Exact inference's step: per candidate goal k, ``log π̃_k(a)`` ``[N, K]`` and candidate
    k's ``f_other`` state one step on.

    obs_other_view ``[N, D]`` and actions ``[N]`` as for :func:`infer_other_goal`; z_self
    ``[N, K]`` the inferring agent's own goal (second goal slot); states ``[N, K, H]``:
    row n's ``f_other`` state for each candidate, each advanced with ``onehot(k)`` only.
    One network step per candidate, without gradients.
    """
    N, K = z_self.shape
    log_liks, hs, cs = [], [], []
    with torch.no_grad():
        for k in range(K):
            candidate = torch.zeros_like(z_self)
            candidate[:, k] = 1.0
            state = LSTMState(states.h[:, k], states.c[:, k])
            out, new = net.step(obs_other_view, candidate, z_self, state)
            log_pi = F.log_softmax(out.logits, dim=-1)
            log_liks.append(log_pi.gather(1, actions[:, None]).squeeze(1))
            hs.append(new.h)
            cs.append(new.c)
    return torch.stack(log_liks, 1), LSTMState(torch.stack(hs, 1), torch.stack(cs, 1))


def update_log_posterior(
    log_posterior: torch.Tensor, log_likelihoods: torch.Tensor
) -> torch.Tensor:
    """Bayes' rule in logs: the log-posterior ``[N, K]`` after one more observed action
    (``log_likelihoods`` ``[N, K]``, :func:`goal_log_likelihoods`), normalised so that the
    sums stay bounded over an episode (its argmax and softmax are those of the plain sum)."""
    return F.log_softmax(log_posterior + log_likelihoods, dim=-1)
