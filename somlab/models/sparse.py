"""Few-hot observations as index lists, and the LSTM input projection computed from them.

The games' observations are few-hot (SPEC §3): on Coin's default egocentric frame 127 of
1350 features are non-zero. The LSTM's input projection ``obs @ W`` is the largest matrix
product of acting and of the learner's unroll; computed from the non-zero features only it is
the same sum over far fewer terms (exact up to the order of the summation): a forward pass
is one ``embedding_bag`` (a weighted sum of the rows of ``W`` the features pick), and the
weight gradient ``obsᵀ @ grad`` is another ``embedding_bag``, over the rows of ``grad``
grouped by feature. The goal inputs (dense, a few columns) and the biases join the same
sum as entries of each row (:func:`append_columns`, :func:`bag_weight`), so that the LSTM's
whole input projection is one ``embedding_bag`` forward and one backward.

:class:`SparseRows` holds a ``[..., D]`` tensor as ``idx``/``val`` ``[..., F]`` (F = most
non-zeros of any row; padding entries have value 0 and add exactly 0); indexing and
transposing act on the leading dimensions, so it goes wherever the dense rows went.

**Base rows.** Most of a grid observation's non-zeros say where the grid is and which of
its cells are empty ("inside" and "empty" planes: 127 of Coin's ~128), and they are the
same for every episode with the viewer in the same cell. Given such a *basis* (``basis``
``[nb, D]``; :class:`SparseObserver`'s is the empty board seen from each cell) and each
row's entry in it (``base`` ``[...]``), the row is ``basis[base] + residual`` and only the
residual's non-zeros are listed (Coin: ~26 instead of ~128: the coins and the other agent,
each +1 in its plane and -1 in "empty"). The projection adds ``(basis @ W)[base]``, one small matrix
product and a row gather; both parts are exact sums of the same terms up to their order
(the residual's values are exact differences of the games' 0/1 features).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple

import torch
import torch.nn.functional as F


@dataclass(frozen=True)
class SparseRows:
    """Rows of a ``[..., dim]`` tensor as their non-zero entries: ``idx`` (feature indices,
    long) and ``val`` (values), both ``[..., F]``."""

    idx: torch.Tensor
    val: torch.Tensor
    dim: int
    base: torch.Tensor | None = None
    """``[...]`` long: each row's base row in ``basis`` (None: no base rows)."""
    basis: torch.Tensor | None = None
    """``[nb, dim]`` dense base rows, shared by all rows (not indexed with them)."""

    @property
    def shape(self) -> torch.Size:
        """The dense shape ``[..., dim]``."""
        return torch.Size((*self.idx.shape[:-1], self.dim))

    def _with(self, idx: torch.Tensor, val: torch.Tensor, base: torch.Tensor | None) -> SparseRows:
        return SparseRows(idx, val, self.dim, base, self.basis)

    def __getitem__(self, key) -> SparseRows:
        """Indexes the leading dimensions (any key that leaves the last one alone)."""
        base = self.base[key] if self.base is not None else None
        return self._with(self.idx[key], self.val[key], base)

    def transpose(self, a: int, b: int) -> SparseRows:
        """Swaps two leading dimensions (non-negative ``a``, ``b``)."""
        base = self.base.transpose(a, b) if self.base is not None else None
        return self._with(self.idx.transpose(a, b), self.val.transpose(a, b), base)

    def to_dense(self) -> torch.Tensor:
        out = self.val.new_zeros(self.shape)
        if self.base is not None:
            out[..., : self.basis.shape[-1]] += self.basis[self.base].to(out.dtype)
        return out.scatter_add_(-1, self.idx, self.val)


def _pad(rows: SparseRows, width: int) -> SparseRows:
    extra = width - rows.idx.shape[-1]
    if extra == 0:
        return rows
    return rows._with(F.pad(rows.idx, (0, extra)), F.pad(rows.val, (0, extra)), rows.base)


def cat_rows(parts: list[SparseRows], dim: int) -> SparseRows:
    """``torch.cat`` of the dense tensors, along a leading dimension ``dim`` (>= 0); the
    parts have the same basis (the same tensor) or none."""
    if len({id(p.basis) for p in parts}) != 1:
        raise ValueError("only sparse rows over the same basis can be concatenated")
    width = max(p.idx.shape[-1] for p in parts)
    parts = [_pad(p, width) for p in parts]
    base = torch.cat([p.base for p in parts], dim) if parts[0].base is not None else None
    return parts[0]._with(
        torch.cat([p.idx for p in parts], dim), torch.cat([p.val for p in parts], dim), base
    )


def take_rows(x: torch.Tensor | SparseRows, index: torch.Tensor) -> torch.Tensor | SparseRows:
    """``x[index]`` for a long ``index`` of any shape into the first dimension, of dense rows
    or :class:`SparseRows`: the same rows, gathered with ``index_select`` (several times
    faster than indexing with ``[]`` on the CPU)."""

    def take(t: torch.Tensor) -> torch.Tensor:
        return t.index_select(0, index.reshape(-1)).view(*index.shape, *t.shape[1:])

    if isinstance(x, SparseRows):
        base = take(x.base) if x.base is not None else None
        return x._with(take(x.idx), take(x.val), base)
    return take(x)


def take_columns(x: torch.Tensor | SparseRows, cols: torch.Tensor) -> torch.Tensor | SparseRows:
    """``x[:, arange(P)[:, None], cols]`` of ``[K, P, N, ...]`` dense rows or
    :class:`SparseRows` (``cols`` ``[P, M]``) -> ``[K, P, M, ...]``, as one ``index_select``
    over the flattened ``P * N`` columns: the same entries, gathered faster."""
    P, M = cols.shape
    N = x.shape[2]
    flat = (cols + torch.arange(P, device=cols.device)[:, None] * N).reshape(-1)

    def take(t: torch.Tensor) -> torch.Tensor:
        return t.flatten(1, 2).index_select(1, flat).view(t.shape[0], P, M, *t.shape[3:])

    if isinstance(x, SparseRows):
        base = take(x.base) if x.base is not None else None
        return x._with(take(x.idx), take(x.val), base)
    return take(x)


Observations = torch.Tensor | SparseRows
"""Observation rows ``[..., D]``, dense or as their non-zeros. Both kinds index and
transpose alike, :func:`cat_observations` concatenates either, :func:`as_sparse` gives the
non-zeros of either, and ``to_dense`` / the tensor itself is the dense view: code that
carries observations (the rollout, the learners) need not ask which kind it holds."""


def cat_observations(parts: list[Observations], dim: int) -> Observations:
    """``torch.cat`` along a leading dimension, of dense rows or of :class:`SparseRows`."""
    if isinstance(parts[0], SparseRows):
        return cat_rows(parts, dim)
    return torch.cat(parts, dim)


def as_sparse(x: Observations) -> SparseRows:
    """``x`` as its non-zeros (:func:`sparse_rows` of dense rows; sparse rows as they are)."""
    return x if isinstance(x, SparseRows) else sparse_rows(x)


def stack_rows(parts: list[SparseRows]) -> SparseRows:
    """``torch.stack`` of the dense tensors (a new leading dimension)."""
    return cat_rows([p[None] for p in parts], dim=0)


def sparse_rows(
    x: torch.Tensor, base: torch.Tensor | None = None, basis: torch.Tensor | None = None
) -> SparseRows:
    """The non-zero entries of each row of ``x`` ``[..., D]``, in feature order; one host
    sync (the most non-zeros of any row). With ``base`` ``[...]`` and ``basis`` ``[nb, D]``
    (see the module's docstring), those of ``x - basis[base]``."""
    lead, dim = x.shape[:-1], x.shape[-1]
    if (base is None) != (basis is None):
        raise ValueError("base and basis go together")
    if basis is not None:
        if basis.shape[-1] != dim or base.shape != lead:
            raise ValueError(
                f"a basis {tuple(basis.shape)} and base {tuple(base.shape)} "
                f"do not fit rows {tuple(x.shape)}"
            )
        x = x - basis[base].to(x.dtype)
    flat = x.reshape(-1, dim)
    rows, cols = (flat != 0).nonzero(as_tuple=True)
    return rows_from_entries(rows, cols, flat[rows, cols], lead, dim, base, basis)


def rows_from_entries(
    rows: torch.Tensor,
    cols: torch.Tensor,
    vals: torch.Tensor,
    lead: tuple[int, ...] | torch.Size,
    dim: int,
    base: torch.Tensor | None = None,
    basis: torch.Tensor | None = None,
) -> SparseRows:
    """:class:`SparseRows` ``[*lead, dim]`` from its entries ``(rows, cols, vals)`` ``[n]``
    (rows index the flattened leading dimensions; entries row by row, in feature order);
    one host sync (the most entries of any row)."""
    n = math.prod(lead)
    dev = vals.device
    counts = torch.bincount(rows, minlength=n)
    width = max(int(counts.max()), 1) if n else 1
    pos = torch.arange(rows.shape[0], device=dev) - (counts.cumsum(0) - counts)[rows]
    idx = torch.zeros(n, width, dtype=torch.long, device=dev)
    val = torch.zeros(n, width, dtype=vals.dtype, device=dev)
    idx[rows, pos] = cols
    val[rows, pos] = vals
    return SparseRows(idx.view(*lead, width), val.view(*lead, width), dim, base, basis)


class SparseObserver:
    """A grid game's observations as base rows and the non-zeros beyond them (the module's
    "base rows"), made from what the game observes without building the dense rows.

    The game gives what a viewer sees, ``game.board(viewer)`` (the object planes, the
    viewer's cell, the other's plane, the agent features), and how boards are laid out as
    observations, ``game.layout(...)``; this class keeps the rest. The basis is the empty
    board seen from each cell, ``[H*W, obs_dim]`` (row ``row * W + col``), and a row's base
    is its viewer's cell. The residual lives on the board: the objects, the other agent, and
    "empty" minus the empty board's (-1 where something but the viewer stands); the
    "self"/"inside" plane is all in the base row. The egocentric window only moves a cell by
    the viewer's offset, which keeps the feature order: one gather through a lookup built
    once. tests/models/test_sparse.py checks ``observe(v).to_dense() == game.observe(v)``.
    """

    def __init__(self, game) -> None:
        self.game = game
        H, W, dev = game.height, game.width, game.device
        cells = torch.arange(H * W, device=dev)
        pos = torch.stack([cells // W, cells % W], dim=1)
        n = cells.shape[0]
        self.basis = game.layout(
            torch.zeros(n, game.num_object_planes, H, W, device=dev),
            pos,
            torch.zeros(n, H, W, device=dev),
            torch.zeros(n, 2 * game.num_agent_features, device=dev),
        )
        """``[H*W, obs_dim]``: the empty board (no objects, no other, no agent features)
        seen from each cell."""
        self._columns = self._egocentric_columns() if game.frame == "egocentric" else None

    def base(self, viewer: torch.Tensor) -> torch.Tensor:
        """Each episode's row of :attr:`basis` for ``viewer`` ``[B]``: the viewer's cell."""
        game = self.game
        pos = game.pos[
            torch.arange(game.batch_size, device=game.device), viewer.to(game.device).long()
        ]
        return pos[:, 0] * game.width + pos[:, 1]

    def observe(self, viewer: torch.Tensor) -> SparseRows:
        """``game.observe(viewer)`` ``[B, obs_dim]`` as :class:`SparseRows` over
        :attr:`basis`."""
        game = self.game
        planes, self_pos, other_plane, per_agent = game.board(viewer)
        B = self_pos.shape[0]
        self_plane = game.location_plane(self_pos)
        occupied = planes.amax(dim=1) + self_plane + other_plane
        empty = (occupied == 0).float() - (1.0 - self_plane)
        board = torch.cat(
            [planes, torch.zeros_like(planes[:, :1]), other_plane[:, None], empty[:, None]], dim=1
        )
        flat = board.flatten(1)
        if per_agent.shape[1]:
            flat = torch.cat([flat, per_agent], dim=1)
        rows, cols = (flat != 0).nonzero(as_tuple=True)
        values = flat[rows, cols]
        base = self.base(viewer)
        if self._columns is not None:
            cols = self._columns.view(-1)[base[rows] * flat.shape[1] + cols]
        return rows_from_entries(rows, cols, values, (B,), game.obs_dim, base, self.basis)

    def _egocentric_columns(self) -> torch.Tensor:
        """``[H*W, C*H*W + F]`` long: where feature ``j`` of the absolute board (planes, then
        agent features) lands in the egocentric observation of a viewer in cell ``v`` (the
        window moves a cell by the viewer's offset; agent features follow the window's
        planes)."""
        game = self.game
        H, W, dev = game.height, game.width, game.device
        cells, window = H * W, (2 * H - 1) * (2 * W - 1)
        C = game.num_object_planes + 3
        j = torch.arange(C * cells, device=dev)
        plane, cell = j // cells, j % cells
        v = torch.arange(cells, device=dev)[:, None]
        r = cell // W - v // W + H - 1
        c = cell % W - v % W + W - 1
        board = plane * window + r * (2 * W - 1) + c  # [cells, C * cells]
        feats = torch.arange(2 * game.num_agent_features, device=dev) + C * window
        return torch.cat([board, feats.expand(cells, -1)], dim=1)


class _BagSum(torch.autograd.Function):
    """Weighted sums of rows of a weight: ``out[b] = Σ_j val[b, j] · weight[idx[b, j]]``;
    weight ``[R, O]``, idx/val ``[bags, F]`` -> ``[bags, O]``. Differentiable in ``weight``
    only (the observations never need a gradient)."""

    @staticmethod
    def forward(ctx, weight: torch.Tensor, idx: torch.Tensor, val: torch.Tensor) -> torch.Tensor:
        ctx.save_for_backward(idx, val)
        ctx.rows = weight.shape[0]
        return F.embedding_bag(idx, weight, per_sample_weights=val, mode="sum")

    @staticmethod
    def backward(ctx, grad: torch.Tensor):
        idx, val = ctx.saved_tensors
        return _sum_by_row(_entries_by_row(idx, val, ctx.rows), grad), None, None


class _EntriesByRow(NamedTuple):
    """The entries of bags ``idx``/``val`` ``[bags, F]`` grouped by the weight row they read:
    in a stable order (by row, then by position), each entry's bag, the offset of each row's
    group and the entries' values (:func:`_entries_by_row`)."""

    bags: torch.Tensor
    offsets: torch.Tensor
    values: torch.Tensor


def _entries_by_row(idx: torch.Tensor, val: torch.Tensor, rows: int) -> _EntriesByRow:
    """Groups the entries by row (a stable sort of their indices, so the order of summation
    is fixed) for :func:`_sum_by_row`; ``rows``: the weight's rows."""
    width = idx.shape[1]
    keys = idx.reshape(-1)
    if rows <= 2**15:  # narrower keys sort faster on CPU: int16 1.1 ms, int32 2.0,
        keys = keys.to(torch.int16)  # int64 3.9 for Coin's 163840 entries
    elif rows <= 2**31:
        keys = keys.to(torch.int32)
    keys, order = torch.sort(keys, stable=True)
    counts = torch.bincount(keys, minlength=rows)
    return _EntriesByRow(
        order.div(width, rounding_mode="floor"),
        counts.cumsum(0) - counts,
        val.reshape(-1).index_select(0, order),  # a gather: index_select is ~5x faster than []
    )


def _sum_by_row(entries: _EntriesByRow, grad: torch.Tensor) -> torch.Tensor:
    """The weight gradient of a bag sum from the output gradient ``grad`` ``[bags, O]``:
    ``grad_w[r]`` = the sum of ``val · grad[bag]`` over the entries ``(bag, r)``, each row's
    group of ``grad`` rows summed by one ``embedding_bag`` -> ``[rows, O]`` (a new tensor)."""
    return F.embedding_bag(
        entries.bags,
        grad.contiguous().to(entries.values.dtype),
        offsets=entries.offsets,
        per_sample_weights=entries.values,
        mode="sum",
    )


def _features_present(x: SparseRows, P: int, D: int) -> torch.Tensor:
    """``[P, D]`` bool: which features any of agent p's rows of ``x`` (base rows given) has;
    every feature beyond the basis's (appended columns, :func:`append_columns`) counts as
    present (no base row cancels there: their gradient sums are exact).

    Counts the rows per feature: those whose base row has it, plus the residual's entries
    that add it, minus those that take it away (whole numbers, exact in float32)."""
    nb, d = x.basis.shape
    base = x.base.reshape(P, -1)
    dev = base.device
    rows_per_base = torch.zeros(P, nb, device=dev).scatter_add_(
        1, base, torch.ones(base.shape, device=dev)
    )
    count = torch.ones(P, D, device=dev)
    count[:, :d] = rows_per_base @ (x.basis != 0).float()
    idx = x.idx.reshape(P, -1, x.idx.shape[-1])
    inside = idx < d
    cell = base[..., None] * d + idx.clamp(max=d - 1)
    before = x.basis.reshape(-1).index_select(0, cell.reshape(-1)).view(cell.shape) * inside
    after = before + x.val.reshape(idx.shape).to(before.dtype)
    change = ((after != 0).float() - (before != 0).float()) * inside
    flat = idx + torch.arange(P, device=dev).view(P, 1, 1) * D
    count.view(-1).index_add_(0, flat.reshape(-1), change.reshape(-1))
    return count > 0


_BASIS_ROWS: list[tuple[torch.Tensor, int, SparseRows]] = []


def _basis_rows(basis: torch.Tensor) -> SparseRows:
    """``sparse_rows(basis)``, kept for the last few bases (a game's basis is one tensor for
    the whole run; the entry holds it, so its identity cannot be reused, and its version)."""
    for seen, version, rows in _BASIS_ROWS:
        if seen is basis and version == basis._version:
            return rows
    rows = sparse_rows(basis)
    _BASIS_ROWS[:] = [(basis, basis._version, rows), *_BASIS_ROWS[:3]]
    return rows


_TABLE_ENTRIES: list[tuple[torch.Tensor, int, tuple, tuple]] = []


def _table_entries(
    basis: torch.Tensor, P: int, D: int, dtype: torch.dtype
) -> tuple[torch.Tensor, torch.Tensor, _EntriesByRow]:
    """The bags of :func:`basis_table` over a ``[P * D, O]`` weight (``idx``, ``val``
    ``[P * nb, F]``) and their entries by row, for the learner's :class:`_LearnerBag`: the
    same tensors every call for a run's basis, so they are kept for the last few."""
    key = (P, D, dtype)
    for seen, version, k, entries in _TABLE_ENTRIES:
        if seen is basis and version == basis._version and k == key:
            return entries
    rows = _basis_rows(basis)
    idx = rows.idx + torch.arange(P, device=basis.device).view(P, 1, 1) * D  # [P, nb, F]
    val = rows.val.to(dtype).expand(P, -1, -1)
    idx, val = idx.flatten(0, 1), val.flatten(0, 1)
    entries = (idx, val, _entries_by_row(idx, val, P * D))
    _TABLE_ENTRIES[:] = [(basis, basis._version, key, entries), *_TABLE_ENTRIES[:3]]
    return entries


class _LearnerBag(torch.autograd.Function):
    """:func:`bag_weight` of ``w`` ``[P, D, O]``, a basis and ``biases`` for a learner:
    differentiable in ``w`` and the biases, and ``w``'s gradient zeroed on the rows ``~keep``
    ``[P, D]`` (:func:`_features_present`).

    The same values and gradients as ``bag_weight`` over ``w`` with such a zeroing identity
    before it, in one node: ``w``'s two gradients (through its own rows and through the
    basis table) are summed in place into the table's new gradient tensor and the rows
    zeroed in place, where autograd made a new ``[P, D, O]`` tensor for the sum, a zero one
    and another for the zeroing (Door's is 31 MB). ``table``: :func:`_table_entries`."""

    @staticmethod
    def forward(ctx, w, keep, table, *biases):
        P, D, O = w.shape
        idx, val, entries = table
        flat = w.reshape(P * D, O)
        parts = [flat, F.embedding_bag(idx, flat, per_sample_weights=val, mode="sum")]
        parts += [b.reshape(P, O) for b in biases]
        ctx.save_for_backward(keep)
        ctx.entries, ctx.table_rows = entries, idx.shape[0]
        ctx.bias_shapes = [b.shape for b in biases]
        return torch.cat(parts)

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, grad):
        (keep,) = ctx.saved_tensors
        rows = keep.numel()  # P * D
        start = rows + ctx.table_rows
        grad_w = _sum_by_row(ctx.entries, grad[rows:start])  # through the table: new
        grad_w.add_(grad[:rows])  # + through w's own rows
        grad_w.masked_fill_(~keep.reshape(rows, 1), 0.0)
        grad_b = []
        for i, shape in enumerate(ctx.bias_shapes):
            part = grad[start + i * shape[0] : start + (i + 1) * shape[0]]
            grad_b.append(part.reshape(shape) if ctx.needs_input_grad[3 + i] else None)
        return grad_w.view(keep.shape + grad.shape[-1:]), None, None, *grad_b


def basis_table(basis: torch.Tensor, w: torch.Tensor) -> torch.Tensor:
    """``basis @ w[p, :D]`` for each agent p: basis ``[nb, D]`` (dense base rows), w
    ``[P, D', O]`` (``D' >= D``) -> ``[P, nb, O]``, from the basis's own non-zeros (the same
    kernel as the residual's; differentiable in ``w``)."""
    rows = _basis_rows(basis)
    P, D, O = w.shape
    idx = rows.idx + torch.arange(P, device=w.device).view(P, 1, 1) * D  # [P, nb, F]
    val = rows.val.to(w.dtype).expand(P, -1, -1)
    out = _BagSum.apply(w.reshape(P * D, O), idx.flatten(0, 1), val.flatten(0, 1))
    return out.view(P, -1, O)


def bag_weight(
    w: torch.Tensor, basis: torch.Tensor | None = None, biases: tuple[torch.Tensor, ...] = ()
) -> torch.Tensor:
    """The rows that :func:`sparse_matmul` sums, ``[R, O]``: those of ``w`` ``[P, D, O]``,
    then (with a ``basis``) the :func:`basis_table`'s ``[P, nb, O]``, then each bias's
    ``[P, O]`` (``[P, 1, O]`` accepted). Acting builds it once per batch (the weights are
    fixed) and passes it; the learner's unroll builds it on every call (differentiable)."""
    P, D, O = w.shape
    parts = [w.reshape(P * D, O)]
    if basis is not None:
        parts.append(basis_table(basis, w).reshape(-1, O))
    parts += [b.reshape(P, O) for b in biases]
    return torch.cat(parts)


def append_columns(x: SparseRows, values: torch.Tensor, first: int) -> SparseRows:
    """``x`` with the dense features ``values`` ``[..., g]`` (the same leading shape) at
    columns ``first .. first + g`` (``first >= x.dim``), as entries: the goal inputs
    after the observation, so that one :func:`sparse_matmul` computes the LSTM's whole
    input projection. The new columns are none of the basis's."""
    if first < x.dim:
        raise ValueError(f"columns from {first} would overlap the rows' {x.dim} features")
    g = values.shape[-1]
    cols = torch.arange(first, first + g, device=x.idx.device).expand(*x.idx.shape[:-1], g)
    return SparseRows(
        torch.cat([x.idx, cols], -1),
        torch.cat([x.val, values.to(x.val.dtype)], -1),
        first + g,
        x.base,
        x.basis,
    )


def sparse_matmul(
    x: SparseRows,
    w: torch.Tensor,
    biases: tuple[torch.Tensor, ...] = (),
    bag: torch.Tensor | None = None,
) -> torch.Tensor:
    """``x.to_dense() @ w[:, :D] + Σ biases`` per agent: x ``[P, ..., D]`` (sparse rows), w
    ``[P, D', O]`` with ``D' >= D`` (only its first D rows are used, so the LSTM's whole input
    weight can be passed without a copy), biases ``[P, 1, O]`` -> ``[P, ..., O]``; the
    gradient flows to ``w`` and the biases. The whole sum is one ``embedding_bag`` over the
    rows of :func:`bag_weight`: each row's non-zeros, its base row and each bias (value 1).

    With base rows, ``(basis @ W)[base]`` is added: the basis's own non-zeros through the
    same product (a ``[P, nb, O]`` table), summed as one more entry of each row. A feature
    that no row has (its base rows list it, every row's residual takes it away again) gets
    exactly zero gradient, as in the dense product, not the rounding left of a sum minus the
    same sum (which Adam would turn into a full step). ``bag``: :func:`bag_weight` of ``w``,
    ``x.basis`` and ``biases``, when the caller has it (then no gradient flows)."""
    if x.dim > w.shape[1]:
        raise ValueError(f"sparse rows of width {x.dim} cannot multiply a [{w.shape[1]}, ·] weight")
    if x.val.requires_grad and torch.is_grad_enabled():
        raise ValueError("sparse_matmul is differentiable in the weights only, not in x")
    P, D, O = w.shape
    lead = x.idx.shape[1:-1]
    dev = w.device
    agent = torch.arange(P, device=dev).view(P, 1, 1)
    idx = x.idx.reshape(P, -1, x.idx.shape[-1])
    n = idx.shape[1]
    columns, values = [idx + agent * D], [x.val.reshape(P, n, -1).to(w.dtype)]
    start = P * D
    if x.base is not None:
        nb = x.basis.shape[0]
        columns.append(x.base.reshape(P, n, 1) + start + agent * nb)
        start += P * nb
    for _ in biases:
        columns.append((start + agent).expand(P, n, 1))
        start += P
    values += [values[0].new_ones(P, n, 1)] * (len(columns) - 1)
    if bag is None:
        if x.base is not None and w.requires_grad and torch.is_grad_enabled():
            table = _table_entries(x.basis, P, D, w.dtype)
            bag = _LearnerBag.apply(w, _features_present(x, P, D), table, *biases)
        else:
            bag = bag_weight(w, x.basis, biases)
    elif bag.shape != (start, O):
        raise ValueError(f"a bag weight {tuple(bag.shape)} does not fit {(start, O)}")
    out = _BagSum.apply(
        bag, torch.cat(columns, -1).flatten(0, 1), torch.cat(values, -1).flatten(0, 1)
    )
    return out.view(P, *lead, O)
