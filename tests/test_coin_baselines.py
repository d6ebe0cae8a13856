"""experiments/coin_baselines.py: what it counts at a move that collects a coin, on a
hand-made Coin position, and its output on a shipped network."""

from __future__ import annotations

import functools
import importlib.util
import math
import sys
from pathlib import Path

import pytest
import torch

from somlab.backend.records import StepRecord
from somlab.games.coin import CoinGame

ROOT = Path(__file__).resolve().parents[1]
SCRIPT = ROOT / "experiments" / "coin_baselines.py"
RIGHT = 3  # the action index of "right" (CoinGame.action_names)


@functools.cache
def script():
    spec = importlib.util.spec_from_file_location("coin_baselines", SCRIPT)
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # its dataclass looks its module up there
    spec.loader.exec_module(module)
    return module


def position() -> CoinGame:
    """Slot 0 (goal colour 0) at (3, 3), slot 1 (goal 1) far away; colour 2 is Neither.
    Next to slot 0: an Other coin (colour 1) to its right, a Neither coin above, an Other
    coin below; elsewhere one more Other coin and two more Neither coins, and a Self coin."""
    game = CoinGame(1, seed=0)
    game.reset()
    game.coins.fill_(-1)
    at = {(3, 4): 1, (2, 3): 2, (4, 3): 1, (0, 0): 1, (7, 7): 2, (7, 0): 2, (0, 7): 0}
    for (y, x), colour in at.items():
        game.coins[0, y * game.width + x] = colour
    game.pos[0] = torch.tensor([[3, 3], [6, 6]])
    game.goals[0] = torch.tensor([0, 1])
    game.collected.zero_()
    game.first_mover[0] = 0
    return game


def record(game: CoinGame, action: int) -> StepRecord:
    """Plays slot 0's ``action`` and returns the step's record, as a backend's recorder sees
    it (the state after the move)."""
    game.step(torch.tensor([action]))
    nan = torch.full((1, 5), math.nan)
    return StepRecord(
        0,
        game,
        torch.tensor([0]),
        torch.tensor([action]),
        torch.tensor([True]),
        torch.full((1, 5), 0.2),
        nan,
        torch.zeros(1, 2, 3),
    )


def test_a_collection_notes_the_board_and_the_coins_next_to_the_mover_before_its_move():
    cb = script()
    game = position()
    before = game.collected.clone()
    rec = record(game, RIGHT)  # onto the Other coin at (3, 4)
    assert game.collected[0, 0].tolist() == [0, 1, 0]
    # before the move: Other coins (3,4) (4,3) (0,0) and Neither (2,3) (7,7) (7,0) on the
    # board, 3 of 6; next to (3, 3): Other right and below, Neither above, 2 of 3
    assert cb.collections(rec, game.goals, before) == [(0, 1, 3 / 6, 2 / 3)]


def test_a_self_coin_or_no_coin_is_not_a_collection_of_other_or_neither():
    cb = script()
    game = position()
    game.coins[0, 3 * game.width + 4] = 0  # a Self coin to the right instead
    before = game.collected.clone()
    assert cb.collections(record(game, RIGHT), game.goals, before) == []
    game = position()
    game.coins[0, 3 * game.width + 4] = -1  # nothing to the right
    before = game.collected.clone()
    assert cb.collections(record(game, RIGHT), game.goals, before) == []


def test_the_script_on_a_shipped_network_prints_both_tables(capsys):
    cb = script()
    ipp = ROOT / "docs" / "results" / "overnight" / "agents" / "coin-ipp-s0.pt"
    assert cb.main([str(ipp), "--episodes", "32"]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert lines[0].endswith("Other against Neither coins") and lines[2].startswith("ipp ")
    assert int(lines[2].split()[1]) == 64  # 32 episodes of IPP against itself: both slots
    assert lines[3].endswith("predicting the other's next action")
    acc, ceiling = float(lines[5].split()[2]), float(lines[5].split()[8])
    assert lines[5].startswith("ipp ") and 0 < acc <= 1 and 0.2 <= ceiling <= 1
    with pytest.raises(SystemExit) as exit_:
        cb.main([str(ipp), "--episodes", "0"])
    assert exit_.value.code == 2 and "--episodes must be at least 1" in capsys.readouterr().err
