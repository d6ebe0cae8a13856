"""The sparse input projection (somlab/models/sparse.py) against the dense matrix product."""

from __future__ import annotations

import pytest
import torch

from somlab.games import make
from somlab.models.sparse import (
    SparseObserver,
    SparseRows,
    append_columns,
    bag_weight,
    basis_table,
    cat_rows,
    sparse_matmul,
    sparse_rows,
    stack_rows,
)
from tests.models import single_thread  # noqa: F401 (autouse fixture)


def few_hot(shape: tuple[int, ...], density: float, seed: int) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    x = (torch.rand(shape, generator=g) < density).float()
    return x * torch.randint(1, 4, shape, generator=g).float()  # values other than 1 too


def test_sparse_rows_round_trip_and_layout():
    x = few_hot((3, 4, 50), 0.1, seed=0)
    x[1, 2] = 0.0  # an all-zero row
    sp = sparse_rows(x)
    assert sp.shape == x.shape
    assert sp.idx.shape[:-1] == x.shape[:-1] and sp.idx.dtype == torch.long
    assert sp.idx.shape[-1] == int((x != 0).sum(-1).max())  # F = most non-zeros of a row
    assert torch.equal(sp.to_dense(), x)
    assert torch.equal(sp.val[1, 2], torch.zeros_like(sp.val[1, 2]))  # padding adds 0
    # indexing and transposing act on the leading dimensions only
    assert torch.equal(sp[1].to_dense(), x[1])
    assert torch.equal(sp[:, torch.tensor([3, 0])].to_dense(), x[:, [3, 0]])
    assert torch.equal(sp.transpose(0, 1).to_dense(), x.transpose(0, 1))


def test_sparse_rows_of_an_all_zero_batch():
    sp = sparse_rows(torch.zeros(4, 7))
    assert sp.idx.shape == (4, 1) and torch.equal(sp.to_dense(), torch.zeros(4, 7))


@pytest.mark.parametrize("extra_rows", [0, 6])
def test_sparse_matmul_forward_and_weight_gradient_equal_the_dense(extra_rows: int):
    """Same products and same weight gradient as ``x @ w[:, :D]``; ``w`` may have more rows
    (the LSTM's whole input weight, goal rows after the observation's)."""
    P, N, D, O = 3, 11, 40, 8
    x = few_hot((P, 2, N, D), 0.15, seed=1)
    g = torch.Generator().manual_seed(2)
    w = torch.randn(P, D + extra_rows, O, generator=g, dtype=torch.float64)
    w_dense = w.clone().requires_grad_(True)
    w_sparse = w.clone().requires_grad_(True)
    x64 = x.double()
    dense = torch.einsum("pand,pdo->pano", x64, w_dense[:, :D])
    sparse = sparse_matmul(sparse_rows(x64), w_sparse)
    assert sparse.shape == (P, 2, N, O)
    torch.testing.assert_close(sparse, dense)
    upstream = torch.randn(P, 2, N, O, generator=g, dtype=torch.float64)
    (dense * upstream).sum().backward()
    (sparse * upstream).sum().backward()
    assert w_sparse.grad.abs().sum() > 0
    torch.testing.assert_close(w_sparse.grad, w_dense.grad)
    if extra_rows:  # rows the observations do not reach get no gradient from this product
        assert torch.equal(w_sparse.grad[:, D:], torch.zeros_like(w_sparse.grad[:, D:]))


def test_sparse_matmul_gradcheck():
    x = sparse_rows(few_hot((2, 5, 9), 0.3, seed=3).double())
    w = torch.randn(2, 9, 4, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda w: sparse_matmul(x, w), (w,))


def test_sparse_matmul_refuses_rows_wider_than_the_weight():
    with pytest.raises(ValueError, match="width 9"):
        sparse_matmul(sparse_rows(torch.ones(1, 2, 9)), torch.zeros(1, 8, 3))


@pytest.mark.parametrize("game", ["coin", "recipe", "door"])
def test_game_observations_are_few_hot(game: str):
    """The saving is real: each game's observation has few non-zeros (default frame)."""
    env = make(game, batch_size=16, seed=0, frame="egocentric")
    env.reset()
    obs = env.observe(env.acting_agent())
    sp = sparse_rows(obs)
    assert isinstance(sp, SparseRows) and torch.equal(sp.to_dense(), obs)
    assert sp.idx.shape[-1] <= obs.shape[-1] // 4


def test_cat_and_stack_rows_pad_to_the_widest():
    a, b = few_hot((2, 3, 20), 0.1, seed=4), few_hot((2, 3, 20), 0.5, seed=5)
    sa, sb = sparse_rows(a), sparse_rows(b)
    assert sa.idx.shape[-1] < sb.idx.shape[-1]
    assert torch.equal(cat_rows([sa, sb], dim=1).to_dense(), torch.cat([a, b], dim=1))
    assert torch.equal(stack_rows([sa, sb]).to_dense(), torch.stack([a, b]))


def test_rollout_records_the_observations_sparse_and_sequences_read_them():
    """play_batch records the observations as sparse rows over the game's basis only
    (tests/test_rollout.py checks them against the game's dense observations); the
    learner's sequences built from them are those built from the dense observations."""
    from somlab.backend.records import InferenceSettings
    from somlab.config import RunConfig, apply_overrides
    from somlab.factories import build_agents, build_game, learner_kinds
    from somlab.learner import pool_sequences
    from somlab.rollout import play_batch

    config = apply_overrides(RunConfig(), ["game=coin", "model=som", "train.batch_size=6"])
    game = build_game(config, torch.Generator().manual_seed(1))
    agents = build_agents(config, game, learner_kinds(config))
    ids = torch.tensor([[0, 1]] * 6)
    ro = play_batch(game, agents, ids, torch.Generator().manual_seed(0), InferenceSettings.of())
    assert ro.obs is None and ro.obs_rows.base is not None
    sparse_seq, counts = pool_sequences(ro, [0, 1], game.num_goals)
    ro.obs, ro.obs_rows = ro.dense_obs(), None
    dense_seq, counts_dense = pool_sequences(ro, [0, 1], game.num_goals)
    assert isinstance(sparse_seq.obs, SparseRows) and torch.equal(counts, counts_dense)
    assert torch.equal(sparse_seq.obs.to_dense(), dense_seq.obs)
    for a, b in zip(sparse_seq[1:], dense_seq[1:], strict=True):
        assert (a is None and b is None) or torch.equal(a, b)


# --------------------------------------------------------------------------- base rows


def based(x: torch.Tensor, nb: int, seed: int) -> tuple[torch.Tensor, torch.Tensor]:
    """A 0/1 basis ``[nb, D]`` and each row's base so that ``x`` (0/1 rows) is mostly its
    base row: rows are the base row with a few features flipped either way."""
    g = torch.Generator().manual_seed(seed)
    D = x.shape[-1]
    basis = (torch.rand(nb, D, generator=g) < 0.5).float()
    base = torch.randint(0, nb, x.shape[:-1], generator=g)
    flip = torch.rand(x.shape, generator=g) < 0.1
    rows = torch.where(flip, 1.0 - basis[base], basis[base])
    return rows, base, basis


def test_sparse_rows_over_a_basis_round_trip_and_keep_their_base():
    x, base, basis = based(torch.zeros(3, 4, 30), nb=5, seed=6)
    sp = sparse_rows(x, base, basis)
    plain = sparse_rows(x)
    assert sp.idx.shape[-1] < plain.idx.shape[-1]  # only the differences are listed
    assert torch.equal(sp.to_dense(), x)
    assert set(sp.val.unique().tolist()) <= {-1.0, 0.0, 1.0}
    assert torch.equal(sp[1].to_dense(), x[1])
    assert torch.equal(sp[:, torch.tensor([3, 0])].to_dense(), x[:, [3, 0]])
    assert torch.equal(sp.transpose(0, 1).to_dense(), x.transpose(0, 1))
    assert torch.equal(cat_rows([sp, sp[:, :2]], dim=1).to_dense(), torch.cat([x, x[:, :2]], 1))
    assert torch.equal(stack_rows([sp[0], sp[2]]).to_dense(), torch.stack([x[0], x[2]]))
    with pytest.raises(ValueError, match="same basis"):
        cat_rows([sp, sparse_rows(x)], dim=0)
    with pytest.raises(ValueError, match="do not fit"):
        sparse_rows(x, base[0], basis)
    with pytest.raises(ValueError, match="go together"):
        sparse_rows(x, base)


@pytest.mark.parametrize("extra_rows", [0, 6])
def test_sparse_matmul_over_a_basis_equals_the_dense(extra_rows: int):
    """With base rows: the same products and weight gradient as the dense ``x @ w``, and a
    feature that no row has gets exactly zero gradient although base rows list it."""
    P, N, D, O = 3, 9, 24, 8
    x, base, basis = based(torch.zeros(P, 2, N, D), nb=4, seed=7)
    x[..., 5] = 0.0  # in some base rows, in no row: the residual takes it away everywhere
    assert basis[:, 5].any()
    g = torch.Generator().manual_seed(8)
    w = torch.randn(P, D + extra_rows, O, generator=g, dtype=torch.float64)
    w_dense = w.clone().requires_grad_(True)
    w_sparse = w.clone().requires_grad_(True)
    dense = torch.einsum("pand,pdo->pano", x.double(), w_dense[:, :D])
    sparse = sparse_matmul(sparse_rows(x.double(), base, basis), w_sparse)
    torch.testing.assert_close(sparse, dense)
    upstream = torch.randn(P, 2, N, O, generator=g, dtype=torch.float64)
    (dense * upstream).sum().backward()
    (sparse * upstream).sum().backward()
    torch.testing.assert_close(w_sparse.grad, w_dense.grad)
    assert torch.equal(w_sparse.grad[:, 5], torch.zeros_like(w_sparse.grad[:, 5]))
    assert (w_sparse.grad[:, :5] != 0).any()


def test_sparse_matmul_with_its_bag_weight_given_is_the_same_product():
    """Acting builds ``bag_weight`` once per batch and passes it: the same numbers."""
    P, N, D, O = 2, 7, 20, 6
    x, base, basis = based(torch.zeros(P, N, D), nb=4, seed=12)
    rows = sparse_rows(x, base, basis)
    w = torch.randn(P, D + 3, O, generator=torch.Generator().manual_seed(14))
    b = torch.randn(P, 1, O, generator=torch.Generator().manual_seed(15))
    table = basis_table(basis, w)
    torch.testing.assert_close(table, torch.einsum("bd,pdo->pbo", basis, w[:, :D]))
    bag = bag_weight(w, basis, (b,))
    assert bag.shape == (P * (D + 3) + P * 4 + P, O)
    assert torch.equal(sparse_matmul(rows, w, (b,), bag), sparse_matmul(rows, w, (b,)))
    with pytest.raises(ValueError, match="bag weight"):
        sparse_matmul(rows, w, (), bag)  # built with a bias, used without


@pytest.mark.parametrize("with_basis", [False, True])
def test_appended_goal_columns_and_biases_equal_the_dense_projection(with_basis: bool):
    """The LSTM's input projection as one bag sum: observation rows (over a basis or not),
    dense goal columns appended after them and two biases give the dense ``[x, z] @ w + b1 +
    b2``, with the same gradients for ``w`` and both biases; the weight rows between the
    observation's and the goals' (no input reaches them) get exactly zero gradient."""
    P, N, D, G, O = 2, 9, 16, 3, 8
    g = torch.Generator().manual_seed(21)
    if with_basis:
        x, base, basis = based(torch.zeros(P, N, D), nb=3, seed=22)
        rows = sparse_rows(x.double(), base, basis)
    else:
        x = few_hot((P, N, D), 0.2, seed=22)
        rows = sparse_rows(x.double())
    z = torch.softmax(torch.randn(P, N, G, generator=g, dtype=torch.float64), -1)
    first = D + 2  # two weight rows between the observation's and the goals'
    w = torch.randn(P, first + G, O, generator=g, dtype=torch.float64)
    b1, b2 = (torch.randn(P, 1, O, generator=g, dtype=torch.float64) for _ in range(2))
    dense_in = [t.clone().requires_grad_(True) for t in (w, b1, b2)]
    sparse_in = [t.clone().requires_grad_(True) for t in (w, b1, b2)]
    wd, b1d, b2d = dense_in
    full = torch.cat([x.double(), torch.zeros(P, N, 2, dtype=torch.float64), z], -1)
    dense = torch.einsum("pnd,pdo->pno", full, wd) + b1d + b2d
    wide = append_columns(rows, z, first)
    assert wide.dim == first + G and torch.equal(wide.to_dense(), full)
    sparse = sparse_matmul(wide, sparse_in[0], tuple(sparse_in[1:]))
    torch.testing.assert_close(sparse, dense)
    upstream = torch.randn(P, N, O, generator=g, dtype=torch.float64)
    (dense * upstream).sum().backward()
    (sparse * upstream).sum().backward()
    for a, b in zip(sparse_in, dense_in, strict=True):
        torch.testing.assert_close(a.grad, b.grad)
    assert torch.equal(sparse_in[0].grad[:, D:first], torch.zeros(P, 2, O, dtype=torch.float64))
    with pytest.raises(ValueError, match="overlap"):
        append_columns(rows, z, D - 1)


def test_sparse_matmul_refuses_values_that_want_a_gradient():
    """The bag sum is differentiable in the weights only: values that need a gradient
    (SPP's undetached h_opp) must not lose it silently."""
    rows = sparse_rows(torch.eye(3)[None])
    z = torch.ones(1, 3, 2, requires_grad=True)
    with pytest.raises(ValueError, match="weights only"):
        sparse_matmul(append_columns(rows, z, 3), torch.zeros(1, 5, 4))


def test_sparse_matmul_over_a_basis_zeroes_a_cancelled_feature_in_float32():
    """In float32 a base row's sum minus the residual's is rounding, not zero; the feature
    that no row has must still get exactly 0 (Adam would make a full step of rounding)."""
    P, N, D, O = 1, 300, 10, 16
    basis = torch.ones(3, D)
    x = torch.ones(P, N, D)
    x[..., 0] = 0.0  # every row's residual takes feature 0 away
    base = torch.randint(0, 3, (P, N), generator=torch.Generator().manual_seed(13))
    w = torch.randn(P, D, O, generator=torch.Generator().manual_seed(9), requires_grad=True)
    out = sparse_matmul(sparse_rows(x, base, basis), w)
    (out * torch.randn(out.shape, generator=torch.Generator().manual_seed(10))).sum().backward()
    assert torch.equal(w.grad[:, 0], torch.zeros_like(w.grad[:, 0]))
    assert (w.grad[:, 1:] != 0).all()


def test_sparse_matmul_over_a_basis_gradcheck():
    x, base, basis = based(torch.zeros(2, 5, 9), nb=3, seed=11)
    rows = sparse_rows(x.double(), base, basis)
    w = torch.randn(2, 9, 4, dtype=torch.float64, requires_grad=True)
    b = torch.randn(2, 1, 4, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda w, b: sparse_matmul(rows, w, (b,)), (w, b))


@pytest.mark.parametrize("frame", ["egocentric", "absolute"])
@pytest.mark.parametrize("game", ["coin", "recipe", "door"])
def test_game_observation_is_its_base_row_plus_few_non_zeros(game: str, frame: str):
    """Every observation (both viewers, every step) is the empty board seen from the
    viewer's cell plus a residual far sparser than the observation itself, and
    :class:`SparseObserver` gives that residual, entry for entry, without the dense rows."""
    env = make(game, batch_size=32, seed=0, frame=frame)
    env.reset()
    observer = SparseObserver(env)
    basis = observer.basis
    assert basis.shape == (env.height * env.width, env.obs_dim)
    g = torch.Generator().manual_seed(12)
    for _ in range(env.max_steps):
        for viewer in (env.acting_agent(), 1 - env.acting_agent()):
            obs = env.observe(viewer)
            base = observer.base(viewer)
            sp = sparse_rows(obs, base, basis)
            assert torch.equal(sp.to_dense(), obs)
            built = observer.observe(viewer)  # the same rows, without the dense observation
            assert torch.equal(built.base, base) and built.basis is basis
            assert torch.equal(built.idx, sp.idx) and torch.equal(built.val, sp.val)
            plain = sparse_rows(obs).idx.shape[-1]
            assert sp.idx.shape[-1] <= (plain // 2 if frame == "egocentric" else plain * 3 // 4)
        if env.done.all():
            break
        env.step(torch.randint(0, env.num_actions, (32,), generator=g))
    # on Coin's default frame: 26 residual non-zeros (12 coins and the other agent, each +1
    # in its plane and -1 in "empty") instead of 127
    if game == "coin" and frame == "egocentric":
        env.reset()
        viewer = env.acting_agent()
        sp = sparse_rows(env.observe(viewer), observer.base(viewer), basis)
        assert sp.idx.shape[-1] == 26
