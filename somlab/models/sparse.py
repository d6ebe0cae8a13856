"""Few-hot observations as index lists, and the LSTM input projection computed from them.

The games' observations are few-hot (SPEC §3): on Coin's default egocentric frame 127 of
1350 features are non-zero. The LSTM's input projection ``obs @ W`` is the largest matrix
product of acting and of the learner's unroll; computed from the non-zero features only it is
the same sum over far fewer terms (exact up to the order of the summation): a forward pass
is one ``embedding_bag`` (a weighted sum of the rows of ``W`` the features pick), and the
weight gradient ``obsᵀ @ grad`` is another ``embedding_bag``, over the rows of ``grad``
grouped by feature.

:class:`SparseRows` holds a ``[..., D]`` tensor as ``idx``/``val`` ``[..., F]`` (F = most
non-zeros of any row; padding entries have value 0 and add exactly 0); indexing and
transposing act on the leading dimensions, so it goes wherever the dense rows went.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F


@dataclass(frozen=True)
class SparseRows:
    """Rows of a ``[..., dim]`` tensor as their non-zero entries: ``idx`` (feature indices,
    long) and ``val`` (values), both ``[..., F]``."""

    idx: torch.Tensor
    val: torch.Tensor
    dim: int

    @property
    def shape(self) -> torch.Size:
        """The dense shape ``[..., dim]``."""
        return torch.Size((*self.idx.shape[:-1], self.dim))

    def __getitem__(self, key) -> SparseRows:
        """Indexes the leading dimensions (any key that leaves the last one alone)."""
        return SparseRows(self.idx[key], self.val[key], self.dim)

    def transpose(self, a: int, b: int) -> SparseRows:
        """Swaps two leading dimensions (non-negative ``a``, ``b``)."""
        return SparseRows(self.idx.transpose(a, b), self.val.transpose(a, b), self.dim)

    def to_dense(self) -> torch.Tensor:
        out = self.val.new_zeros(self.shape)
        return out.scatter_add_(-1, self.idx, self.val)


def _pad(rows: SparseRows, width: int) -> SparseRows:
    extra = width - rows.idx.shape[-1]
    if extra == 0:
        return rows
    return SparseRows(F.pad(rows.idx, (0, extra)), F.pad(rows.val, (0, extra)), rows.dim)


def cat_rows(parts: list[SparseRows], dim: int) -> SparseRows:
    """``torch.cat`` of the dense tensors, along a leading dimension ``dim`` (>= 0)."""
    width = max(p.idx.shape[-1] for p in parts)
    parts = [_pad(p, width) for p in parts]
    return SparseRows(
        torch.cat([p.idx for p in parts], dim), torch.cat([p.val for p in parts], dim), parts[0].dim
    )


def stack_rows(parts: list[SparseRows]) -> SparseRows:
    """``torch.stack`` of the dense tensors (a new leading dimension)."""
    return cat_rows([p[None] for p in parts], dim=0)


def sparse_rows(x: torch.Tensor) -> SparseRows:
    """The non-zero entries of each row of ``x`` ``[..., D]``, in feature order; one host
    sync (the most non-zeros of any row)."""
    lead, dim = x.shape[:-1], x.shape[-1]
    flat = x.reshape(-1, dim)
    rows, cols = (flat != 0).nonzero(as_tuple=True)
    counts = torch.bincount(rows, minlength=flat.shape[0])
    width = max(int(counts.max()), 1) if flat.shape[0] else 1
    pos = torch.arange(rows.shape[0], device=x.device) - (counts.cumsum(0) - counts)[rows]
    idx = torch.zeros(flat.shape[0], width, dtype=torch.long, device=x.device)
    val = torch.zeros(flat.shape[0], width, dtype=x.dtype, device=x.device)
    idx[rows, pos] = cols
    val[rows, pos] = flat[rows, cols]
    return SparseRows(idx.view(*lead, width), val.view(*lead, width), dim)


class _SparseMatmul(torch.autograd.Function):
    """``x @ w[p]`` for each agent p: x sparse rows ``[P, N, F]`` (indices < D), w ``[P, D, O]``;
    differentiable in ``w`` only (the observations never need a gradient)."""

    @staticmethod
    def forward(ctx, w: torch.Tensor, idx: torch.Tensor, val: torch.Tensor) -> torch.Tensor:
        P, D, O = w.shape
        width = idx.shape[-1]
        offset = torch.arange(P, device=idx.device).view(P, 1, 1) * D
        flat_idx = (idx + offset).reshape(-1, width)  # [P * N, F] rows of w viewed [P * D, O]
        flat_val = val.reshape(-1, width)
        out = F.embedding_bag(
            flat_idx, w.reshape(P * D, O), per_sample_weights=flat_val, mode="sum"
        )
        ctx.save_for_backward(flat_idx, flat_val)
        ctx.w_shape = (P, D, O)
        return out.view(P, -1, O)

    @staticmethod
    def backward(ctx, grad: torch.Tensor):
        # grad_w[f] = sum of val * grad[bag] over the entries (bag, f): group the entries by
        # feature (a stable sort of their indices, so the order of summation is fixed) and
        # sum each group's rows of ``grad`` with one embedding_bag over ``grad``.
        flat_idx, flat_val = ctx.saved_tensors
        P, D, O = ctx.w_shape
        bags, width = flat_idx.shape
        keys = flat_idx.reshape(-1)
        if P * D < 2**31:
            keys = keys.to(torch.int32)  # sorts several times faster than int64 on CPU
        keys, order = torch.sort(keys, stable=True)
        counts = torch.bincount(keys, minlength=P * D)
        grad_w = F.embedding_bag(
            order.div(width, rounding_mode="floor"),
            grad.reshape(bags, O).to(flat_val.dtype),
            offsets=counts.cumsum(0) - counts,
            per_sample_weights=flat_val.reshape(-1)[order],
            mode="sum",
        )
        return grad_w.view(P, D, O), None, None


def sparse_matmul(x: SparseRows, w: torch.Tensor) -> torch.Tensor:
    """``x.to_dense() @ w[:, :D]`` per agent: x ``[P, ..., D]`` (sparse rows), w
    ``[P, D', O]`` with ``D' >= D`` (only its first D rows are used, so the LSTM's whole input
    weight can be passed without a copy) -> ``[P, ..., O]``; the gradient flows to ``w``."""
    if x.dim > w.shape[1]:
        raise ValueError(f"sparse rows of width {x.dim} cannot multiply a [{w.shape[1]}, ·] weight")
    P, lead = w.shape[0], x.idx.shape[1:-1]
    idx = x.idx.reshape(P, -1, x.idx.shape[-1])
    val = x.val.reshape(P, -1, x.val.shape[-1]).to(w.dtype)
    return _SparseMatmul.apply(w, idx, val).view(P, *lead, w.shape[-1])
