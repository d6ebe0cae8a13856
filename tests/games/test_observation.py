"""Observation layout and the self/other swap (somlab.games.base), and reset determinism."""

from __future__ import annotations

import pytest
import torch

from somlab.games import GAMES, make


def split(game, obs: torch.Tensor) -> dict[str, torch.Tensor]:
    """Cuts an observation into object planes, self, other, empty and per-agent features."""
    cells = game.height * game.width
    p = game.num_object_planes * cells
    f = game.num_agent_features
    return {
        "objects": obs[:, :p],
        "self": obs[:, p : p + cells],
        "other": obs[:, p + cells : p + 2 * cells],
        "empty": obs[:, p + 2 * cells : p + 3 * cells],
        "feat_viewer": obs[:, p + 3 * cells : p + 3 * cells + f],
        "feat_other": obs[:, p + 3 * cells + f :],
    }


def played(name: str, batch: int = 64, steps: int = 7, seed: int = 3):
    game = make(name, batch_size=batch, seed=seed)
    game.reset()
    gen = torch.Generator().manual_seed(seed)
    for _ in range(steps):
        game.step(torch.randint(0, game.num_actions, (batch,), generator=gen))
    return game


@pytest.mark.parametrize(("name", "size"), [("coin", 384), ("recipe", 184), ("door", 900)])
def test_observation_sizes(name, size):
    game = make(name, batch_size=5)
    game.reset()
    assert game.obs_dim == size
    obs = game.observe(torch.zeros(5, dtype=torch.long))
    assert obs.shape == (5, size)
    assert obs.dtype == torch.float32
    assert ((obs == 0) | (obs == 1)).all()


@pytest.mark.parametrize("name", ["coin", "recipe", "door"])
def test_self_other_swap(name):
    game = played(name)
    B = game.batch_size
    o0 = split(game, game.observe(torch.zeros(B, dtype=torch.long)))
    o1 = split(game, game.observe(torch.ones(B, dtype=torch.long)))
    assert torch.equal(o0["objects"], o1["objects"])
    assert torch.equal(o0["empty"], o1["empty"])
    assert torch.equal(o0["self"], o1["other"])
    assert torch.equal(o0["other"], o1["self"])
    assert torch.equal(o0["feat_viewer"], o1["feat_other"])
    assert torch.equal(o0["feat_other"], o1["feat_viewer"])
    # one location each, at the slot's cell
    for o, viewer in ((o0, 0), (o1, 1)):
        assert (o["self"].sum(1) == 1).all()
        cell = game.pos[:, viewer, 0] * game.width + game.pos[:, viewer, 1]
        assert (o["self"].argmax(1) == cell).all()
    apart = (game.pos[:, 0] != game.pos[:, 1]).any(1)
    assert apart.any()
    full0 = game.observe(torch.zeros(B, dtype=torch.long))
    full1 = game.observe(torch.ones(B, dtype=torch.long))
    assert (full0 != full1).any(1)[apart].all()
    # a mixed viewer tensor picks per episode
    viewer = torch.arange(B) % 2
    mixed = game.observe(viewer)
    assert torch.equal(mixed, torch.where(viewer[:, None] == 0, full0, full1))


def expected_vector(size: int, ones: list[int]) -> torch.Tensor:
    v = torch.zeros(size)
    v[ones] = 1.0
    return v


def test_coin_feature_indices():
    game = make("coin", batch_size=1)
    game.reset()
    game.coins.fill_(-1)
    game.coins[0, 1 * 8 + 2] = 0  # colour 0 at (1, 2)
    game.coins[0, 7 * 8 + 0] = 2  # colour 2 at (7, 0)
    game.pos[0] = torch.tensor([[3, 4], [0, 7]])
    occupied = {1 * 8 + 2, 7 * 8 + 0, 3 * 8 + 4, 0 * 8 + 7}
    objects = [0 * 64 + 1 * 8 + 2, 2 * 64 + 7 * 8 + 0]
    empty = [5 * 64 + c for c in range(64) if c not in occupied]
    ones0 = objects + [3 * 64 + 3 * 8 + 4, 4 * 64 + 0 * 8 + 7] + empty
    ones1 = objects + [3 * 64 + 0 * 8 + 7, 4 * 64 + 3 * 8 + 4] + empty
    assert torch.equal(game.observe(torch.tensor([0]))[0], expected_vector(384, ones0))
    assert torch.equal(game.observe(torch.tensor([1]))[0], expected_vector(384, ones1))
    # both agents on one cell: self and other both set there, one fewer empty cell
    game.pos[0, 1] = torch.tensor([3, 4])
    obs = game.observe(torch.tensor([0]))[0]
    assert obs[3 * 64 + 28].item() == 1.0 and obs[4 * 64 + 28].item() == 1.0
    assert obs[5 * 64 + 7].item() == 1.0  # (0, 7) is free again
    assert obs[320:].sum().item() == 64 - 3


def test_recipe_feature_indices():
    game = make("recipe", batch_size=1)
    game.reset()
    game.items.fill_(-1)
    game.items[0, 0, 1] = 0  # sun at (0, 1)
    game.items[0, 2, 4] = 2  # moon at (2, 4)
    game.pos[0] = torch.tensor([[1, 0], [1, 5]])
    game.picked[0] = torch.tensor([[2, 1, 0, 0], [0, 0, 0, 1]])
    occupied = {0 * 6 + 1, 2 * 6 + 4, 1 * 6 + 0, 1 * 6 + 5}
    objects = [0 * 24 + 0 * 6 + 1, 2 * 24 + 2 * 6 + 4]
    empty = [6 * 24 + c for c in range(24) if c not in occupied]
    # features: type * 2 + level (level 0: >= 1 held, level 1: >= 2 held)
    feats0 = [168 + 0, 168 + 1, 168 + 2]  # sun >= 1, sun >= 2, star >= 1
    feats1 = [168 + 6]  # lightning >= 1
    ones0 = objects + [4 * 24 + 6, 5 * 24 + 11] + empty + feats0 + [f + 8 for f in feats1]
    ones1 = objects + [4 * 24 + 11, 5 * 24 + 6] + empty + feats1 + [f + 8 for f in feats0]
    assert torch.equal(game.observe(torch.tensor([0]))[0], expected_vector(184, ones0))
    assert torch.equal(game.observe(torch.tensor([1]))[0], expected_vector(184, ones1))


def test_door_feature_indices():
    game = make("door", batch_size=1)
    game.reset()
    game.pos[0] = torch.tensor([[2, 4], [3, 8]])  # agent 1 on switch 3
    cells = 45
    static = []
    for k in range(5):
        static += [
            k * cells + k * 9 + 0,  # goal k
            (5 + k) * cells + k * 9 + 1,  # door k
            (10 + k) * cells + k * 9 + 8,  # switch k
        ]
    door_open = [16 * cells + 3 * 9 + 1]
    empty = [19 * cells + r * 9 + c for r in range(5) for c in range(2, 8) if (r, c) != (2, 4)]
    ones0 = static + door_open + [17 * cells + 2 * 9 + 4, 18 * cells + 3 * 9 + 8] + empty
    ones1 = static + door_open + [17 * cells + 3 * 9 + 8, 18 * cells + 2 * 9 + 4] + empty
    assert torch.equal(game.observe(torch.tensor([0]))[0], expected_vector(900, ones0))
    assert torch.equal(game.observe(torch.tensor([1]))[0], expected_vector(900, ones1))
    # the block plane (15) is empty in the default layout
    assert game.observe(torch.tensor([0]))[0, 15 * cells : 16 * cells].sum().item() == 0


def _state(game) -> dict[str, torch.Tensor]:
    names = ("pos", "goals", "first_mover", "coins", "items")
    return {n: getattr(game, n).clone() for n in names if hasattr(game, n)}


@pytest.mark.parametrize("name", sorted(GAMES))
def test_same_seed_same_reset_different_seed_different(name):
    a, b, c = (make(name, batch_size=32, seed=s) for s in (5, 5, 6))
    for g in (a, b, c):
        g.reset()
    sa, sb, sc = _state(a), _state(b), _state(c)
    assert all(torch.equal(sa[k], sb[k]) for k in sa)
    assert not all(torch.equal(sa[k], sc[k]) for k in sa)
    # a second reset draws a new layout, again the same for the same seed
    a.reset()
    b.reset()
    sa2, sb2 = _state(a), _state(b)
    assert all(torch.equal(sa2[k], sb2[k]) for k in sa2)
    assert not all(torch.equal(sa[k], sa2[k]) for k in sa)
    # an explicit generator with the same seed gives the same draws
    d = make(name, batch_size=32, generator=torch.Generator().manual_seed(5))
    d.reset()
    sd = _state(d)
    assert all(torch.equal(sa[k], sd[k]) for k in sa)


@pytest.mark.parametrize("name", sorted(GAMES))
def test_same_seed_same_trajectory(name):
    runs = []
    for _ in range(2):
        game = make(name, batch_size=16, seed=8)
        game.reset()
        gen = torch.Generator().manual_seed(1)
        obs, rewards = [], []
        while not game.done.all():
            obs.append(game.observe(game.acting_agent()))
            res = game.step(torch.randint(0, game.num_actions, (16,), generator=gen))
            rewards.append(res.rewards)
        runs.append((torch.stack(obs), torch.stack(rewards)))
    assert torch.equal(runs[0][0], runs[1][0])
    assert torch.equal(runs[0][1], runs[1][1])
