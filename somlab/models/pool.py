"""Several agents of one kind as one batched program: stacked parameters, step, unroll, inference.

Door trains a pool of 5 agents (Coin two, Recipe one or two of a kind); each keeps its own
parameters. Here they are stacked along a leading pool dimension ``P`` and every layer of
:class:`~somlab.models.network.PolicyNetwork` becomes one batched matrix product over the P
agents (``torch.baddbmm``), so that acting, SOM's goal inference and the learner's unroll
cost one pass for the whole pool instead of one per agent. The rows (episodes) each agent
plays are grouped with a padded index (:class:`RowGroups`, ``[P, M]``, M the most rows any
agent has) and put back in row order afterwards; padding rows are computed and discarded.

The method is unchanged: each function is the stacked twin of a per-agent one —
:func:`step` / :func:`unroll` of ``PolicyNetwork.step`` / ``unroll``, and
:func:`infer_and_advance` of :func:`~somlab.models.inference.infer_other_goal` followed by
:func:`~somlab.models.inference.advance_other_state` (the same SGD iterations on ``z̃_other``
only, the same saved recurrent state for every iteration; the observation, own-goal and
recurrent parts of the gates computed once per step; each iteration's gradient written out
by hand, :func:`~somlab.models.kernels.inference_iteration`,
and the unroll's backpropagation through time too, :class:`_Recurrence`);
tests/models/test_pool.py and tests/models/test_kernels.py check each against its twin and
against autograd. Exact inference (``inference.method = "exact"``) is
:func:`goal_log_likelihoods`, the twin of
:func:`~somlab.models.inference.goal_log_likelihoods`: every (episode, candidate goal) pair
in one batched step, the input gates' share of the observation made once per episode
(tests/models/test_exact_inference.py). The ``Agent`` modules
stay the owners of the weights (checkpoints, ``load_run``, evaluation): a pool is a
stacked copy (:func:`stack_parameters`, and :func:`write_back` after an update).

Shapes: stacked weights are stored transposed, ``[P, in, out]``, biases ``[P, 1, out]``;
:func:`step` takes ``[P, M, ...]`` inputs, :func:`unroll` ``[T, P, M, ...]`` (time first,
as ``PolicyNetwork.unroll`` and the learner's sequences).
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import NamedTuple

import torch
import torch.nn.functional as F

from somlab.models import kernels
from somlab.models.agents import Agent
from somlab.models.network import LSTMState, NetOutput, lstm_update
from somlab.models.sparse import (
    SparseRows,
    append_columns,
    bag_weight,
    sparse_matmul,
    take_rows,
)

# ----------------------------------------------------------------------------- rows


class RowGroups(NamedTuple):
    """``N`` rows grouped per pool member, each group in row order.

    index ``[P, M]``: the row held by each (member, position); padding positions hold row 0.
    mask ``[P, M]``: which positions hold a real row. flat ``[N]``: each row's position in the
    flattened ``[P * M]``.
    """

    index: torch.Tensor
    mask: torch.Tensor
    flat: torch.Tensor

    def gather(self, x: torch.Tensor) -> torch.Tensor:
        """``[N, ...]`` -> ``[P, M, ...]`` (dense rows or SparseRows)."""
        return take_rows(x, self.index)

    def scatter(self, y: torch.Tensor) -> torch.Tensor:
        """``[P, M, ...]`` -> ``[N, ...]`` (padding dropped)."""
        return y.flatten(0, 1).index_select(0, self.flat)


def group_rows(member: torch.Tensor, size: int) -> RowGroups:
    """Groups rows by ``member`` ``[N]`` (pool positions in ``[0, size)``); one host sync (M)."""
    n, dev = member.shape[0], member.device
    counts = torch.bincount(member, minlength=size)
    width = int(counts.max()) if n else 0
    order = torch.argsort(member, stable=True)
    starts = counts.cumsum(0) - counts
    rank = torch.empty_like(member)
    rank[order] = torch.arange(n, device=dev) - starts[member[order]]
    flat = member * width + rank
    index = torch.zeros(size * width, dtype=torch.long, device=dev)
    index[flat] = torch.arange(n, device=dev)
    mask = torch.zeros(size * width, dtype=torch.bool, device=dev)
    mask[flat] = True
    return RowGroups(index.view(size, width), mask.view(size, width), flat)


# ----------------------------------------------------------------------------- parameters


class StackedPolicy(NamedTuple):
    """The parameters of P :class:`PolicyNetwork` s: weights ``[P, in, out]``, biases
    ``[P, 1, out]`` (``predict`` only for IPP)."""

    obs_dim: int
    goal_dim: int
    w_in: torch.Tensor
    b_in: torch.Tensor
    w_hh: torch.Tensor
    b_hh: torch.Tensor
    w_fc1: torch.Tensor
    b_fc1: torch.Tensor
    w_fc2: torch.Tensor
    b_fc2: torch.Tensor
    w_policy: torch.Tensor
    b_policy: torch.Tensor
    w_value: torch.Tensor
    b_value: torch.Tensor
    w_predict: torch.Tensor | None
    b_predict: torch.Tensor | None
    obs_bag: torch.Tensor | None = None
    """The rows the sparse input projection sums, :func:`~somlab.models.sparse.bag_weight`
    of ``w_in``, the observation basis and ``b_in``, for acting with fixed weights; None:
    each projection builds them."""

    @property
    def size(self) -> int:
        return self.w_in.shape[0]

    @property
    def hidden(self) -> int:
        return self.w_hh.shape[1]

    def input_blocks(self) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Row blocks of the (transposed) LSTM input weight for ``s``, ``z_a`` and ``z_b``."""
        a = self.obs_dim
        b = a + self.goal_dim
        return self.w_in[:, :a], self.w_in[:, a:b], self.w_in[:, b:]


class StackedAgent(NamedTuple):
    """P agents of one kind: the policy networks and (SPP) the opponent networks."""

    kind: str
    net: StackedPolicy
    opponent: StackedPolicy | None


def group_by_kind(agents: list[Agent]) -> list[list[int]]:
    """Indices of the agents that stack together (same kind, same parameter shapes), in order
    of first appearance: one group for Door's pool or Coin's pair, up to two for Recipe."""
    groups: dict[tuple, list[int]] = {}
    for i, agent in enumerate(agents):
        key = (agent.kind, tuple((n, p.shape) for n, p in agent.named_parameters()))
        groups.setdefault(key, []).append(i)
    return list(groups.values())


def stack_parameters(agents: list[Agent], requires_grad: bool = False) -> dict[str, torch.Tensor]:
    """The agents' parameters stacked (a copy), ``{name: [P, ...]}`` over the names of
    ``Agent.named_parameters()``: weight matrices transposed, ``[P, in, out]``, so that
    each layer is ``torch.baddbmm(bias, x, weight)``; biases ``[P, out]``. With
    ``requires_grad`` the stacked tensors are leaves for an optimiser."""
    if len({(a.kind, tuple(p.shape for p in a.parameters())) for a in agents}) != 1:
        raise ValueError("only agents of one kind and one size can be stacked")
    per_agent = [dict(a.named_parameters()) for a in agents]
    with torch.no_grad():
        return {
            name: torch.stack([p[name].t() if p[name].dim() == 2 else p[name] for p in per_agent])
            .contiguous()
            .requires_grad_(requires_grad)
            for name in per_agent[0]
        }


def unstack(x: torch.Tensor, index: int) -> torch.Tensor:
    """Agent ``index``'s tensor in its own parameter's layout (undoes the transpose)."""
    return x[index].t().contiguous() if x.dim() == 3 else x[index].clone()


@torch.no_grad()
def write_back(params: Mapping[str, torch.Tensor], agents: list[Agent]) -> None:
    """Copies stacked parameters (:func:`stack_parameters` layout) into the agents."""
    for i, agent in enumerate(agents):
        for name, p in agent.named_parameters():
            x = params[name][i]
            p.copy_(x.t() if x.dim() == 2 else x)


def stacked_policy(
    params: Mapping[str, torch.Tensor], prefix: str, obs_dim: int, goal_dim: int
) -> StackedPolicy:
    """A :class:`StackedPolicy` view of ``params`` (:func:`stack_parameters`, names under
    ``prefix``); differentiable."""

    def weight(name: str) -> torch.Tensor:
        return params[f"{prefix}{name}.weight"]

    def bias(name: str) -> torch.Tensor:
        return params[f"{prefix}{name}.bias"].unsqueeze(1)

    has_predict = f"{prefix}predict.weight" in params
    return StackedPolicy(
        obs_dim,
        goal_dim,
        weight("w_in"),
        bias("w_in"),
        weight("w_hh"),
        bias("w_hh"),
        weight("fc1"),
        bias("fc1"),
        weight("fc2"),
        bias("fc2"),
        weight("policy"),
        bias("policy"),
        weight("value"),
        bias("value"),
        weight("predict") if has_predict else None,
        bias("predict") if has_predict else None,
    )


def stacked_agent(
    kind: str, params: Mapping[str, torch.Tensor], obs_dim: int, goal_dim: int
) -> StackedAgent:
    """The :class:`StackedAgent` view of :func:`stack_parameters` output."""
    net = stacked_policy(params, "net.", obs_dim, goal_dim)
    opponent = stacked_policy(params, "opponent_net.", obs_dim, goal_dim) if kind == "spp" else None
    return StackedAgent(kind, net, opponent)


def stack_agents(agents: list[Agent], basis: torch.Tensor | None = None) -> StackedAgent:
    """The agents' current weights stacked for acting (no gradient); with the observation
    ``basis`` (sparse observations), the rows of the input projection once (``obs_bag``)."""
    first = agents[0]
    stack = stacked_agent(
        first.kind, stack_parameters(agents), first.net.obs_dim, first.net.goal_dim
    )
    if basis is None:
        return stack

    def with_bag(net: StackedPolicy | None) -> StackedPolicy | None:
        return (
            None if net is None else net._replace(obs_bag=bag_weight(net.w_in, basis, (net.b_in,)))
        )

    return stack._replace(net=with_bag(stack.net), opponent=with_bag(stack.opponent))


# ----------------------------------------------------------------------------- network


def _linear(x: torch.Tensor, w: torch.Tensor, b: torch.Tensor | None = None) -> torch.Tensor:
    """``x @ w + b`` per agent: x ``[P, ..., in]``, w ``[P, in, out]``, b ``[P, 1, out]``
    (None: no bias)."""
    shape = x.shape
    flat = x.reshape(shape[0], -1, shape[-1])
    out = torch.bmm(flat, w) if b is None else torch.baddbmm(b, flat, w)
    return out.view(*shape[:-1], w.shape[-1])


BAG_GOAL_COLUMNS = 16
"""Goal inputs up to this wide join the input projection's bag sum as entries (each costs
about as much as a column of the matrix product, without the product's add and bias
passes); wider ones (SPP's hidden state as z_b, 64 or 128 columns) go through a product."""


def input_gates(
    net: StackedPolicy,
    obs: torch.Tensor | SparseRows,
    z_a: torch.Tensor,
    z_b: torch.Tensor | None,
    with_b_hh: bool = False,
) -> torch.Tensor:
    """``PolicyNetwork.input_gates`` for ``[P, ..., ·]`` inputs (``with_b_hh``: plus the
    recurrent bias, as the unroll wants them); ``obs`` dense or, the fast path,
    :class:`~somlab.models.sparse.SparseRows` (the same sum over its non-zeros, the goals
    and the biases: one ``embedding_bag``)."""
    no_b = z_b is None or net.w_in.shape[1] == net.obs_dim + net.goal_dim
    if not isinstance(obs, SparseRows):
        parts = [obs, z_a] if no_b else [obs, z_a, z_b]
        bias = net.b_in + net.b_hh if with_b_hh else net.b_in
        return _linear(torch.cat(parts, dim=-1), net.w_in, bias)
    biases = (net.b_in, net.b_hh) if with_b_hh else (net.b_in,)
    bag = net.obs_bag if not with_b_hh else None  # acting's bag holds b_in only
    goals = z_a if no_b else torch.cat([z_a, z_b], dim=-1)
    wide = goals.shape[-1] > BAG_GOAL_COLUMNS  # SPP's z_b = h_opp, H columns
    if wide or (goals.requires_grad and torch.is_grad_enabled()):
        # a product for the goals: cheaper for many columns, and differentiable in them
        # (the bag sum is in the weights only: SPP's h_opp, not detached, needs it)
        w_goals = net.input_blocks()[1] if no_b else net.w_in[:, net.obs_dim :]
        out = sparse_matmul(obs, net.w_in, biases, bag)
        return out + _linear(goals.to(w_goals.dtype), w_goals)
    return sparse_matmul(append_columns(obs, goals, net.obs_dim), net.w_in, biases, bag)


def cell(net: StackedPolicy, gates_in: torch.Tensor, state: LSTMState) -> LSTMState:
    """``PolicyNetwork.cell``: one LSTM step from input gates ``[P, M, 4H]``."""
    return lstm_update(gates_in + _linear(state.h, net.w_hh, net.b_hh), state.c)


def _trunk(net: StackedPolicy, h: torch.Tensor) -> torch.Tensor:
    return F.elu(_linear(F.elu(_linear(h, net.w_fc1, net.b_fc1)), net.w_fc2, net.b_fc2))


class _Heads(torch.autograd.Function):
    """The output layers of P agents as one product: ``x`` ``[P, n, H]`` through the heads'
    weights ``[P, H, k_i]`` and biases ``[P, 1, k_i]`` (given as ``w_1, b_1, w_2, b_2, ...``)
    -> each head's ``[P, n, k_i]``; the same values and gradients as one linear layer each.

    The heads are narrow (k = 5 actions, 1 value), and MKL's batched product is slow for
    narrow outputs in the layouts autograd picks, so the forward is ``x @ w`` with ``w``
    stored out-major and the weight gradient ``(dᵀ @ x)ᵀ`` rather than ``xᵀ @ d`` (the
    timings are in docs/PERFORMANCE.md). A head whose output the loss does not use gets no
    gradient (None), as its own layer would (SPP's opponent value head)."""

    @staticmethod
    def forward(ctx, x, *params):
        sizes = [w.shape[-1] for w in params[0::2]]
        w_t = torch.cat(params[0::2], -1).transpose(1, 2).contiguous()  # [P, K, H]
        out = torch.baddbmm(torch.cat(params[1::2], -1), x, w_t.transpose(1, 2))
        ctx.save_for_backward(x, w_t)
        ctx.sizes = sizes
        ctx.set_materialize_grads(False)
        return tuple(o.contiguous() for o in out.split(sizes, -1))

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, *grads):
        x, w_t = ctx.saved_tensors
        P, n, _ = x.shape
        d = torch.cat(
            [
                g if g is not None else x.new_zeros(P, n, k)
                for g, k in zip(grads, ctx.sizes, strict=True)
            ],
            -1,
        )
        d_x = torch.bmm(d, w_t)
        d_w = torch.bmm(d.transpose(1, 2), x).transpose(1, 2)  # [P, H, K]
        d_b = d.sum(1, keepdim=True)
        out, start = [], 0
        for g, k in zip(grads, ctx.sizes, strict=True):
            if g is None:
                out += [None, None]
            else:
                out += [d_w[..., start : start + k], d_b[..., start : start + k]]
            start += k
        return (d_x, *out)


def heads(net: StackedPolicy, h: torch.Tensor) -> NetOutput:
    """``PolicyNetwork.heads`` for ``[P, ..., H]`` hidden states (one :class:`_Heads`
    product for the policy, value and, IPP, prediction layers)."""
    x = _trunk(net, h)
    params = [net.w_policy, net.b_policy, net.w_value, net.b_value]
    if net.w_predict is not None:
        params += [net.w_predict, net.b_predict]
    outs = _Heads.apply(x.reshape(x.shape[0], -1, x.shape[-1]), *params)
    lead = x.shape[:-1]
    logits, value = outs[0].view(*lead, -1), outs[1].view(lead)
    pred = outs[2].view(*lead, -1) if net.w_predict is not None else None
    return NetOutput(logits, value, pred)


def initial_state(net: StackedPolicy, m: int) -> LSTMState:
    zeros = net.w_hh.new_zeros(net.size, m, net.hidden)
    return LSTMState(zeros, zeros.clone())


def step(
    net: StackedPolicy,
    obs: torch.Tensor,
    z_a: torch.Tensor,
    z_b: torch.Tensor | None,
    state: LSTMState,
) -> tuple[NetOutput, LSTMState]:
    """``PolicyNetwork.step`` for P agents: inputs and state ``[P, M, ...]``."""
    new = cell(net, input_gates(net, obs, z_a, z_b), state)
    return heads(net, new.h), new


class _Recurrence(torch.autograd.Function):
    """The LSTM recurrence of P agents from a zero state: input gates ``[P, T, M, 4H]``
    (``w_in`` part, both biases included) -> hidden states ``[P, T, M, H]``, differentiable
    in the input gates and ``w_hh`` ``[P, H, 4H]``.

    The backward pass is backpropagation through time written out: per step (last to first)
    :func:`~somlab.models.kernels.lstm_cell_backward` and one product with ``w_hhᵀ``; the
    weight gradient is then one product over all steps, not one per step. ``compiled`` runs
    the cell's two kernels compiled."""

    @staticmethod
    def forward(ctx, gates_in, w_hh, compiled: bool):
        step = (
            kernels.compiled(kernels.lstm_cell_forward) if compiled else kernels.lstm_cell_forward
        )
        P, T, M, G = gates_in.shape
        h = c = gates_in.new_zeros(P, M, G // 4)
        hs, cs, saved = [], [], []
        for t in range(T):
            cs.append(c)  # the cell state each step starts from
            # from the zero state the first step's recurrent product is zero: not computed
            gates = torch.baddbmm(gates_in[:, t], h, w_hh) if t else gates_in[:, 0]
            h, c, acts = step(gates, c)
            hs.append(h)
            saved.append(acts)
        hs_all = torch.stack(hs, dim=1)
        ctx.save_for_backward(w_hh, hs_all, *cs, *saved)  # per step: no stacking copies
        ctx.compiled = compiled
        return hs_all

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, d_hs):
        w_hh, hs, *per_step = ctx.saved_tensors
        back = kernels.lstm_cell_backward
        step = kernels.compiled(back) if ctx.compiled else back
        P, T, M, H = hs.shape
        cs, saved = per_step[:T], per_step[T:]
        w_hh_t = w_hh.transpose(1, 2)
        d_gates = []
        d_h = d_hs[:, T - 1]
        d_c = torch.zeros_like(d_h)
        for t in reversed(range(T)):
            g, d_c = step(d_h, d_c, saved[t], cs[t])
            d_gates.append(g)
            if t:
                d_h = d_hs[:, t - 1] + torch.bmm(g, w_hh_t)
        d_gates_in = torch.stack(d_gates[::-1], dim=1)  # [P, T, M, 4H]
        # h before step t is hs[:, t - 1] (zero before the first): one product for all t
        d_w = torch.bmm(
            hs[:, :-1].reshape(P, (T - 1) * M, H).transpose(1, 2),
            d_gates_in[:, 1:].reshape(P, (T - 1) * M, 4 * H),
        )
        return d_gates_in, d_w, None


def unroll(
    net: StackedPolicy,
    obs: torch.Tensor,
    z_a: torch.Tensor,
    z_b: torch.Tensor | None,
    compiled: bool = False,
) -> tuple[NetOutput, torch.Tensor]:
    """``PolicyNetwork.unroll`` for P agents: from a zero state over ``[T, P, M, ...]`` inputs;
    returns outputs ``[T, P, M, ...]`` and hidden states ``[T, P, M, H]``. The recurrence is
    :class:`_Recurrence` (its gradient by hand; compiled kernels with ``compiled``)."""

    def per_agent(x):  # [T, P, M, d] -> [P, T, M, d] (tensor, SparseRows or None)
        return None if x is None else x.transpose(0, 1)

    # [P, T, M, 4H], both biases in: the recurrence adds only h @ w_hh
    gates_in = input_gates(net, per_agent(obs), per_agent(z_a), per_agent(z_b), with_b_hh=True)
    h = _Recurrence.apply(gates_in, net.w_hh, compiled)  # [P, T, M, H]
    out = heads(net, h)
    pred = out.pred_logits.transpose(0, 1) if out.pred_logits is not None else None
    return NetOutput(out.logits.transpose(0, 1), out.value.transpose(0, 1), pred), h.transpose(0, 1)


# ----------------------------------------------------------------------------- inference


def goal_log_likelihoods(
    net: StackedPolicy,
    groups: RowGroups,
    obs_other_view: torch.Tensor | SparseRows,
    z_self: torch.Tensor,
    states: LSTMState,
    actions: torch.Tensor,
) -> tuple[torch.Tensor, LSTMState]:
    """Exact inference's step for ``N`` rows of P agents (``groups``):
    :func:`~somlab.models.inference.goal_log_likelihoods` with every row and candidate goal
    in one step.

    The K candidates of a row differ only in the candidate goal's input block and their
    recurrent states, so the rest of the input gates (the observation, the own goal and the
    biases) is made once per row, not once per (row, candidate) pair; the recurrence, the
    trunk and the heads run on all ``N * K`` pairs.

    obs_other_view ``[N, D]`` (dense or :class:`~somlab.models.sparse.SparseRows`),
    z_self ``[N, K]``, actions ``[N]`` in row order; states ``[N, K, H]`` each row's
    ``f_other`` state per candidate. Returns ``log π̃_k(a)`` ``[N, K]`` and the states one
    step on, ``[N, K, H]``.
    """
    k = z_self.shape[1]
    with torch.no_grad():
        z_self_g = groups.gather(z_self)  # [P, M, K]
        no_candidate = torch.zeros_like(z_self_g)
        shared = input_gates(net, groups.gather(obs_other_view), no_candidate, z_self_g, True)
        h, c = groups.gather(states.h), groups.gather(states.c)  # [P, M, K, H]
        P, M, _, H = h.shape
        recurrent = torch.bmm(h.reshape(P, M * k, H), net.w_hh).view(P, M, k, -1)
        w_candidate = net.input_blocks()[1]  # [P, K, 4H]: candidate k's row is its input
        new = lstm_update(recurrent + shared[:, :, None] + w_candidate[:, None], c)
        log_pi = F.log_softmax(heads(net, new.h.reshape(P, M * k, H)).logits, dim=-1)
        taken = groups.gather(actions)[:, :, None, None].expand(P, M, k, 1)
        log_lik = log_pi.view(P, M, k, -1).gather(-1, taken).squeeze(-1)
    return groups.scatter(log_lik), LSTMState(groups.scatter(new.h), groups.scatter(new.c))


def infer_and_advance(
    net: StackedPolicy,
    groups: RowGroups,
    obs_other_view: torch.Tensor,
    z_self: torch.Tensor,
    z_logits: torch.Tensor,
    saved_state: LSTMState,
    actions: torch.Tensor,
    num_steps: int,
    lr: float,
    temperature: float,
    generator: torch.Generator | None = None,
    live: torch.Tensor | None = None,
    compiled: bool = False,
) -> tuple[torch.Tensor, LSTMState]:
    """SOM's inference for ``N`` rows of P agents (``groups``): the updated estimate ``[N, K]``
    and ``f_other``'s next state (one step on with ``onehot(argmax)`` of it).

    The inputs are those of :func:`~somlab.models.inference.infer_other_goal`, ``[N, ...]``
    in row order (``num_steps``, ``lr`` and ``temperature`` a run's
    :class:`~somlab.config.InferenceConfig`, resolved); row n uses the weights of agent
    ``groups`` puts it with. The loss is a sum over rows and the padding rows feed no loss,
    so each row's estimate receives exactly its own gradient. The Gumbel noise is one
    ``[num_steps, N, K]`` uniform draw from ``generator`` in row order (on the CPU the same
    numbers as one ``[N, K]`` draw per iteration). Each iteration is
    :func:`~somlab.models.kernels.inference_iteration` (the gradient written out by hand),
    as a ``torch.compile`` kernel with ``compiled``.
    """
    w_obs, w_goal_a, w_goal_b = (w.detach() for w in net.input_blocks())
    with torch.no_grad():
        c = groups.gather(saved_state.c)
        # Constant over the iterations: observation, own goal, recurrence and biases.
        obs_g, z_self_g = groups.gather(obs_other_view), groups.gather(z_self)
        if isinstance(obs_g, SparseRows):  # observation, own goal and b_in: one bag sum
            rows = append_columns(obs_g, z_self_g, net.obs_dim + net.goal_dim)
            fixed = sparse_matmul(rows, net.w_in.detach(), (net.b_in.detach(),), net.obs_bag)
        else:
            fixed = torch.baddbmm(net.b_in, obs_g, w_obs).baddbmm_(z_self_g, w_goal_b)
        fixed = fixed.baddbmm_(groups.gather(saved_state.h), net.w_hh).add_(net.b_hh)
        z = groups.gather(z_logits.to(fixed.dtype))
        if num_steps:
            iterations = kernels.inference_iterations
            iterations = kernels.compiled(iterations) if compiled else iterations
            w_goal_a = w_goal_a.contiguous()
            num_actions = net.w_policy.shape[-1]
            target = F.one_hot(groups.gather(actions), num_actions).to(fixed.dtype)
            weight = groups.mask.to(fixed.dtype)
            if live is not None:
                weight = weight * groups.gather(live.to(fixed.dtype))
            lr_t = torch.tensor(lr, dtype=fixed.dtype, device=fixed.device)
            inv_t = torch.tensor(1.0 / temperature, dtype=fixed.dtype, device=fixed.device)
            weights = [x.detach() for x in (net.w_fc1, net.b_fc1, net.w_fc2, net.b_fc2)]
            policy = [net.w_policy.detach(), net.b_policy.detach()]
            # the iterations' noise in one draw: on the CPU the same numbers as one [N, K]
            # draw per iteration (the generator fills a tensor in order)
            shape = (num_steps, *z_logits.shape)
            uniforms = torch.rand(shape, generator=generator, device=z.device)[:, groups.index]
            for chunk in uniforms.split(kernels.ITERATIONS_PER_CALL):
                z = iterations(
                    z, chunk, fixed, c, w_goal_a, *weights, *policy, target, weight, lr_t, inv_t
                )
        onehot = F.one_hot(z.argmax(-1), z.shape[-1]).to(z.dtype)
        new = lstm_update(torch.baddbmm(fixed, onehot, w_goal_a), c)
    return groups.scatter(z), LSTMState(groups.scatter(new.h), groups.scatter(new.c))
