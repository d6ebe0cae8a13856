"""Scripted reference players (SPEC §4): the yardsticks drawn as horizontal lines in the figures.

Every player is a function ``player(game, generator) -> actions [B] long`` that returns the
action of the current acting agent (``game.acting_agent()``) in every episode of the batch,
fully vectorised. Ties (two equally near targets, two axes that both reduce the distance) are
broken at random with ``generator``, which must live on the game's device.

Players (``SCRIPTED[game][name]``):

- every game: ``"random"``, uniform over the game's actions.
- Coin: ``"greedy-own"`` walks to the nearest (Manhattan) coin of its own colour,
  ``"greedy-both"`` (told the other's goal, like TOG) to the nearest coin of either goal
  colour, ``"greedy-all"`` to the nearest coin of any colour; each passes when no target coin
  is left. Paths are not planned around other coins (stepping on one collects it).
- Recipe: ``"greedy-own"`` walks to the nearest item of a type its recipe still needs
  (needs − picked > 0), picks it when standing on it, passes when nothing needed is left on the
  board; it never picks an unneeded item.
- Door: ``"greedy-own"`` walks to the cell right of its own door, steps into the door when it
  is open (otherwise waits there) and then onto its goal. ``"greedy-both"`` (told the other's
  goal) splits roles: the slot whose Manhattan distance to its own door is smaller (tie: slot
  0) plays ``"greedy-own"``; the other walks to the switch of the other's goal and stays on it.
  The roles are fixed from the positions at the episode's first step (``game.t == 0``) and
  cached per game until the next episode; if the first call of an episode comes later, they
  are fixed from the positions of that call. Door paths assume the default layout without
  block cells (moves in columns ≥ 2 are always valid there).

Bounds (``BOUNDS[game][name]``; not the paper's, issue #29; ``experiments/yardsticks.py``
plays them against each other). They bound what knowing the other's goal can buy; the config
accepts them as scripted models (``somlab.config.BOUND_MODELS``, apart from the paper's
yardsticks) and the reproduction runs the pairs of ``somlab.config.BOUND_PAIRS``:

- Recipe: ``"single-first"`` and ``"doubled-first"`` play ``"greedy-own"`` but first collect
  the type their recipe needs one copy of (two copies of); ``"oracle"`` is told the other's
  recipe and first collects the type both recipes need (the scarce one). That is each role
  at its best: the agent needing one copy of it wins as soon as it holds that copy (the other
  can no longer craft); the agent needing both wins only with both, before the other takes
  either. Without the other's recipe the shared type is the single or the doubled type with
  equal chance, so ``"single-first"`` and ``"doubled-first"`` are each the oracle's play in
  half of the episodes.
- Door: ``"by-position"`` knows nothing of the other's goal. Roles from the positions at the
  episode's first step (cached like ``"greedy-both"``'s): the agent nearer the doors (smaller
  column; tie: slot 0) goes to its own goal as ``"greedy-own"``; the other walks to the switch
  column and then follows the goer's row on it, which opens the goer's door once the goer
  waits beside it.

``play_scripted`` plays a whole batch of episodes with one player per slot (any of
``SCRIPTED`` or ``BOUNDS``), and ``run_scripted`` a scripted run's episodes batch by batch,
logging the metrics training runs log.
"""

from __future__ import annotations

import weakref
from collections import defaultdict
from collections.abc import Callable
from typing import Any

import torch

from somlab.config import RunConfig
from somlab.games.base import TurnBasedGame
from somlab.games.door import DOOR_COL
from somlab.games.recipe import RECIPE_NEEDS

Player = Callable[[TurnBasedGame, torch.Generator], torch.Tensor]


# --------------------------------------------------------------------------- helpers
def _action(game: TurnBasedGame, name: str) -> int:
    return game.action_names.index(name)


def _full(game: TurnBasedGame, value: int) -> torch.Tensor:
    return torch.full((game.batch_size,), value, dtype=torch.long, device=game.device)


def _actor_pos(game: TurnBasedGame) -> tuple[torch.Tensor, torch.Tensor]:
    """Acting slot ``[B]`` and its position ``[B, 2]``."""
    actor = game.acting_agent()
    return actor, game.pos[game._arange, actor]


def _step_toward(
    game: TurnBasedGame, pos: torch.Tensor, target: torch.Tensor, generator: torch.Generator
) -> torch.Tensor:
    """Move action ``[B]`` that reduces the Manhattan distance from ``pos`` to ``target``
    (both ``[B, 2]``): along the axis that does, a random one of the two when both do, pass
    when already there."""
    dr = target[:, 0] - pos[:, 0]
    dc = target[:, 1] - pos[:, 1]
    vertical = torch.where(dr < 0, _action(game, "up"), _action(game, "down"))
    horizontal = torch.where(dc < 0, _action(game, "left"), _action(game, "right"))
    coin = torch.rand(game.batch_size, generator=generator, device=game.device) < 0.5
    use_vertical = (dr != 0) & ((dc == 0) | coin)
    act = torch.where(use_vertical, vertical, horizontal)
    return torch.where((dr == 0) & (dc == 0), _full(game, _action(game, "pass")), act)


def _nearest(
    game: TurnBasedGame, pos: torch.Tensor, wanted: torch.Tensor, generator: torch.Generator
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Nearest wanted cell (Manhattan, random among ties) from ``pos`` ``[B, 2]``.

    ``wanted`` is ``[B, H*W]`` bool. Returns the cell ``[B, 2]``, its distance ``[B]`` and
    whether any cell is wanted ``[B]``.
    """
    cells = torch.arange(game.height * game.width, device=game.device)
    rows, cols = cells // game.width, cells % game.width
    dist = (rows[None] - pos[:, :1]).abs() + (cols[None] - pos[:, 1:]).abs()  # [B, H*W]
    noise = 0.5 * torch.rand(dist.shape, generator=generator, device=game.device)
    key = (dist.float() + noise).masked_fill(~wanted, float("inf"))
    best = key.argmin(dim=1)
    target = torch.stack([rows[best], cols[best]], dim=1)
    return target, dist.gather(1, best[:, None]).squeeze(1), wanted.any(dim=1)


def _random_player(game: TurnBasedGame, generator: torch.Generator) -> torch.Tensor:
    return torch.randint(
        game.num_actions, (game.batch_size,), generator=generator, device=game.device
    )


# --------------------------------------------------------------------------- Coin
def _coin_greedy(which: str) -> Player:
    def player(game: TurnBasedGame, generator: torch.Generator) -> torch.Tensor:
        actor, pos = _actor_pos(game)
        coins = game.coins  # [B, 64] colour or -1
        if which == "all":
            wanted = coins >= 0
        else:
            own = game.goals[game._arange, actor]
            wanted = coins == own[:, None]
            if which == "both":
                wanted |= coins == game.goals[game._arange, 1 - actor][:, None]
        target, _, any_left = _nearest(game, pos, wanted, generator)
        act = _step_toward(game, pos, target, generator)
        return torch.where(any_left, act, _full(game, _action(game, "pass")))

    player.__name__ = f"coin_greedy_{which}"
    return player


# --------------------------------------------------------------------------- Recipe
def _recipe_greedy_own(game: TurnBasedGame, generator: torch.Generator) -> torch.Tensor:
    actor, pos = _actor_pos(game)
    needs = RECIPE_NEEDS.to(game.device)[game.goals[game._arange, actor]]  # [B, 4]
    missing = (needs - game.picked[game._arange, actor]) > 0  # [B, 4]
    items = game.items.flatten(1)  # [B, H*W] type or -1
    wanted = missing.gather(1, items.clamp(min=0)) & (items >= 0)
    target, dist, any_left = _nearest(game, pos, wanted, generator)
    act = _step_toward(game, pos, target, generator)
    act = torch.where(dist == 0, _full(game, _action(game, "pick")), act)
    return torch.where(any_left, act, _full(game, _action(game, "pass")))


def recipe_first_types(game: TurnBasedGame, rule: str) -> torch.Tensor:
    """``[B, 4]`` bool: the item types the acting agent collects first under ``rule``:
    ``"single"`` the type its recipe needs one copy of, ``"doubled"`` the type it needs two
    of, ``"shared"`` the type both slots' recipes need (the oracle, told the other's
    recipe)."""
    actor = game.acting_agent()
    table = RECIPE_NEEDS.to(game.device)
    needs = table[game.goals[game._arange, actor]]  # [B, 4]
    if rule == "single":
        return needs == 1
    if rule == "doubled":
        return needs == 2
    if rule == "shared":
        return (needs > 0) & (table[game.goals[game._arange, 1 - actor]] > 0)
    raise ValueError(f"unknown first-pick rule {rule!r}; choose single, doubled or shared")


def _recipe_first(rule: str) -> Player:
    def player(game: TurnBasedGame, generator: torch.Generator) -> torch.Tensor:
        actor, pos = _actor_pos(game)
        needs = RECIPE_NEEDS.to(game.device)[game.goals[game._arange, actor]]
        missing = (needs - game.picked[game._arange, actor]) > 0  # [B, 4]
        first = missing & recipe_first_types(game, rule)
        items = game.items.flatten(1)  # [B, H*W] type or -1
        on_board = items >= 0
        wanted_first = first.gather(1, items.clamp(min=0)) & on_board
        wanted_any = missing.gather(1, items.clamp(min=0)) & on_board
        # the first types while any copy of them is on the board, then any needed type
        wanted = torch.where(wanted_first.any(1, keepdim=True), wanted_first, wanted_any)
        target, dist, any_left = _nearest(game, pos, wanted, generator)
        act = _step_toward(game, pos, target, generator)
        act = torch.where(dist == 0, _full(game, _action(game, "pick")), act)
        return torch.where(any_left, act, _full(game, _action(game, "pass")))

    player.__name__ = f"recipe_{rule}_first"
    return player


# --------------------------------------------------------------------------- Door
def _door_go_to_goal(
    game: TurnBasedGame, pos: torch.Tensor, goal: torch.Tensor, generator: torch.Generator
) -> torch.Tensor:
    """Walk to the cell right of door ``goal``, enter when open (else wait), then the goal."""
    r, c = pos[:, 0], pos[:, 1]
    beside = torch.stack([goal, torch.full_like(goal, DOOR_COL + 1)], dim=1)
    act = _step_toward(game, pos, beside, generator)
    door_open = game.open_doors()[game._arange, goal]
    at_door_row = r == goal
    left, right, wait = _action(game, "left"), _action(game, "right"), _action(game, "pass")
    act = torch.where(at_door_row & (c == DOOR_COL + 1) & ~door_open, wait, act)
    act = torch.where(at_door_row & (c == DOOR_COL + 1) & door_open, left, act)
    act = torch.where(at_door_row & (c <= DOOR_COL), left, act)
    return torch.where(~at_door_row & (c <= DOOR_COL), right, act)  # leave a wrong alcove


def _door_go_to_switch(
    game: TurnBasedGame, pos: torch.Tensor, row: torch.Tensor, generator: torch.Generator
) -> torch.Tensor:
    """Walk to switch ``row`` and stay on it."""
    switch = torch.stack([row, torch.full_like(row, game.switch_col)], dim=1)
    act = _step_toward(game, pos, switch, generator)
    return torch.where(pos[:, 1] <= DOOR_COL, _action(game, "right"), act)


def _door_greedy_own(game: TurnBasedGame, generator: torch.Generator) -> torch.Tensor:
    actor, pos = _actor_pos(game)
    return _door_go_to_goal(game, pos, game.goals[game._arange, actor], generator)


# game -> (goals tensor of the episode the roles belong to, goer slot [B])
_DOOR_ROLES: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()


def door_roles(game: TurnBasedGame) -> torch.Tensor:
    """``[B]`` the slot that goes to its goal under ``"greedy-both"`` (the other works the
    switch): the one nearer (Manhattan) to its own door, slot 0 on a tie; fixed at the
    episode's first step (see the module docstring)."""
    cached = _DOOR_ROLES.get(game)
    if game.t == 0 or cached is None or cached[0] is not game.goals:
        door = torch.stack([game.goals, torch.full_like(game.goals, DOOR_COL)], dim=2)
        dist = (game.pos - door).abs().sum(dim=2)  # [B, 2]
        goer = (dist[:, 1] < dist[:, 0]).long()
        cached = (game.goals, goer)
        _DOOR_ROLES[game] = cached
    return cached[1]


def _door_greedy_both(game: TurnBasedGame, generator: torch.Generator) -> torch.Tensor:
    actor, pos = _actor_pos(game)
    own = game.goals[game._arange, actor]
    other = game.goals[game._arange, 1 - actor]
    to_goal = _door_go_to_goal(game, pos, own, generator)
    to_switch = _door_go_to_switch(game, pos, other, generator)
    return torch.where(door_roles(game) == actor, to_goal, to_switch)


# game -> (goals tensor of the episode the roles belong to, goer slot [B]), "by-position"
_DOOR_POSITION_ROLES: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()


def door_position_roles(game: TurnBasedGame) -> torch.Tensor:
    """``[B]`` the slot that goes to its goal under ``"by-position"``: the one in the smaller
    column (nearer the doors), slot 0 on a tie; no goal is read. Fixed at the episode's first
    step, as :func:`door_roles`."""
    cached = _DOOR_POSITION_ROLES.get(game)
    if game.t == 0 or cached is None or cached[0] is not game.goals:
        goer = (game.pos[:, 1, 1] < game.pos[:, 0, 1]).long()
        cached = (game.goals, goer)
        _DOOR_POSITION_ROLES[game] = cached
    return cached[1]


def _door_by_position(game: TurnBasedGame, generator: torch.Generator) -> torch.Tensor:
    actor, pos = _actor_pos(game)
    to_goal = _door_go_to_goal(game, pos, game.goals[game._arange, actor], generator)
    goer_row = game.pos[game._arange, 1 - actor, 0]  # the sitter reads the board, not a goal
    to_switch = _door_go_to_switch(game, pos, goer_row, generator)
    return torch.where(door_position_roles(game) == actor, to_goal, to_switch)


# --------------------------------------------------------------------------- registry
SCRIPTED: dict[str, dict[str, Player]] = {
    "coin": {
        "random": _random_player,
        "greedy-own": _coin_greedy("own"),
        "greedy-both": _coin_greedy("both"),
        "greedy-all": _coin_greedy("all"),
    },
    "recipe": {"random": _random_player, "greedy-own": _recipe_greedy_own},
    "door": {
        "random": _random_player,
        "greedy-own": _door_greedy_own,
        "greedy-both": _door_greedy_both,
    },
}


BOUNDS: dict[str, dict[str, Player]] = {
    "recipe": {
        "single-first": _recipe_first("single"),
        "doubled-first": _recipe_first("doubled"),
        "oracle": _recipe_first("shared"),
    },
    "door": {"by-position": _door_by_position},
}
"""Players that bound what knowing the other's goal is worth (issue #29; not the paper's):
playable by :func:`play_scripted`; the config's ``BOUND_MODELS``, run as the pairs of its
``BOUND_PAIRS`` by the reproduction."""


def scripted_names(game_name: str) -> list[str]:
    """Names of the scripted players of game ``game_name``."""
    if game_name not in SCRIPTED:
        raise ValueError(f"unknown game {game_name!r}; choose one of {', '.join(SCRIPTED)}")
    return list(SCRIPTED[game_name])


def scripted_action(name: str, game: TurnBasedGame, generator: torch.Generator) -> torch.Tensor:
    """Action ``[B]`` long of scripted player ``name`` for the acting agent of every episode."""
    return _player(name, game.name)(game, generator)


def _player(name: str, game_name: str) -> Player:
    if game_name not in SCRIPTED:
        raise ValueError(f"no scripted players for game {game_name!r}")
    players = {**SCRIPTED[game_name], **BOUNDS.get(game_name, {})}
    if name not in players:
        raise ValueError(
            f"unknown scripted player {name!r} for {game_name}; choose one of {', '.join(players)}"
        )
    return players[name]


@torch.no_grad()
def play_scripted(
    game: TurnBasedGame, name_per_slot: tuple[str, str], generator: torch.Generator
) -> dict[str, torch.Tensor]:
    """Resets ``game`` and plays its batch to the end with player ``name_per_slot[s]`` in slot
    ``s``. Returns ``game.episode_stats()`` plus ``"return"``: summed rewards ``[B, 2]``."""
    names = tuple(name_per_slot)
    if len(names) != 2:
        raise ValueError(f"name_per_slot needs one name per slot, got {name_per_slot!r}")
    players = [_player(name, game.name) for name in names]  # fail before playing
    game.reset()
    total = torch.zeros(game.batch_size, 2, device=game.device)
    while not bool(game.done.all()):
        a0 = players[0](game, generator)
        if names[1] == names[0]:
            actions = a0
        else:
            a1 = players[1](game, generator)
            actions = torch.where(game.acting_agent() == 0, a0, a1)
        total += game.step(actions).rewards
    return {**game.episode_stats(), "return": total}


def run_scripted(
    config: RunConfig,
    game: TurnBasedGame,
    generator: torch.Generator,
    log: Callable[[dict[str, float], int], None],
    progress: Any = None,
) -> dict[str, float]:
    """Plays ``config.episodes`` on ``game`` (built for the config) with the scripted players
    ``config.model`` and ``config.opponent_model`` (SPEC §4 yardsticks), batch after batch,
    and logs the same metrics as training runs every ``train.log_every`` episodes. Returns
    the last logged metrics."""
    done = 0
    window: dict[str, list[float]] = defaultdict(list)
    next_log = config.train.log_every
    last: dict[str, float] = {}
    while done < config.episodes:
        stats = play_scripted(game, (config.model, config.opponent_model), generator)
        ret = stats.pop("return")
        metrics = _stats_metrics(config.game, stats, ret)
        for k, v in metrics.items():
            window[k].append(v)
        done += game.batch_size
        if progress is not None:
            progress.update(game.batch_size)
        if done >= next_log or done >= config.episodes:
            last = {k: sum(v) / len(v) for k, v in window.items()}
            log(last, done)
            window.clear()
            next_log += config.train.log_every
    return last


def _stats_metrics(
    game: str, stats: dict[str, torch.Tensor], returns: torch.Tensor
) -> dict[str, float]:
    if game == "coin":
        out = {"train/reward": stats["reward"].mean().item()}
        out.update({f"coin/{k}": stats[k].mean().item() for k in ("self", "other", "neither")})
        return out
    if game == "recipe":
        return {
            "train/reward": returns[:, 0].mean().item(),
            "recipe/win": stats["crafted"][:, 0].mean().item(),
            "recipe/win_opponent": stats["crafted"][:, 1].mean().item(),
        }
    return {"train/reward": returns.mean().item(), "door/success": stats["success"].mean().item()}
