"""Why two Coin claims about the baselines do not hold: what a trained Coin run's networks do
when they play, measured in evaluation. Writes nothing; logs no run.

    A=docs/results/overnight/agents
    .venv/bin/python experiments/coin_baselines.py $A/coin-nom-s0.pt $A/coin-ipp-s0.pt
    .venv/bin/python experiments/coin_baselines.py RUN_ID --episodes 4096

**Other against Neither coins** (the report's "baselines collect about as many Other as
Neither coins"). The other agent collects its own goal's coins, which are this agent's
Other coins, so fewer Other than Neither coins are left to find: an agent blind to the two
colours collects fewer Other coins. At each move that collects an Other or a Neither coin it
notes the board just before the move. Per model:

- the Other and Neither coins collected per slot and episode (as the report counts them);
- ``observed``: of the collections of an Other or a Neither coin, the share that were Other;
- ``left``: the share an agent blind to the two colours would take picking among the Other
  and Neither coins left on the board at that moment (the mean, over the same collections,
  of Other / (Other + Neither) left);
- ``next``: the same among the coins next to the agent before its move (where it stands
  already reflects where it went), and ``observed − next``, the one-step choice.

``observed`` near ``left`` says the agent does not tell Other from Neither and the gap in
the counts is what the other agent left; far above it, the agent seeks the other's coins
(SOM and TOG should).

**Predicting the other's actions** (the report's "IPP and SPP predict about 50%"). For an
IPP or SPP slot, at each prediction whose target move is played: ``acc`` (the predicted
action is the one the other then sampled, as ``pred/action_acc`` counts it), ``expected``
(the probability the other's policy gave the predicted action: the same accuracy without
the sampling noise) and ``ceiling`` (the other's largest action probability: what a
predictor that knew the other's policy and the board after its own move would reach). An
accuracy near its ceiling says the number is set by how deterministic the other's trained
policy is, not by the predictor.

Every share has the report's 90% t interval over its events (:func:`analysis.stats.interval`).
"""

from __future__ import annotations

import argparse
import sys
from dataclasses import dataclass, field
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import torch  # noqa: E402

from analysis.stats import interval  # noqa: E402
from somlab.backend.records import StepRecord  # noqa: E402
from somlab.evaluate import EvaluationPlay, eval_seed  # noqa: E402
from somlab.factories import player_kind  # noqa: E402
from somlab.games.base import DOWN, LEFT, RIGHT, UP  # noqa: E402
from somlab.games.coin import COIN_DELTAS  # noqa: E402
from somlab.runs import played_agents  # noqa: E402


@dataclass
class Tally:
    """One model's collections of Other or Neither coins, and its action predictions."""

    other: list[float] = field(default_factory=list)  # 1 where the coin was Other
    board: list[float] = field(default_factory=list)  # Other / (Other + Neither) left
    adjacent: list[float] = field(default_factory=list)  # the same next to the agent
    counts: dict[str, float] = field(default_factory=lambda: {"other": 0.0, "neither": 0.0})
    slots: int = 0  # slot-episodes played
    hit: list[float] = field(default_factory=list)  # predictions: 1 where the action matched
    expected: list[float] = field(default_factory=list)  # the other's probability of it
    ceiling: list[float] = field(default_factory=list)  # the other's largest probability


def collections(
    rec: StepRecord, goals: torch.Tensor, before: torch.Tensor
) -> list[tuple[int, int, float, float]]:
    """The Other or Neither coins collected at this step: (episode, 1 if Other, the Other
    share left on the board, the Other share next to the mover), both before the move.
    ``before``: the collected counts ``[B, 2, 3]`` before this step."""
    game = rec.game
    mover = rec.acting
    pos = game.pos[torch.arange(game.batch_size), mover]  # after the move: the coin's cell
    out = []
    for b in range(game.batch_size):
        a = int(mover[b])
        gained = (game.collected[b, a] - before[b, a]).nonzero()
        if not bool(rec.live[b]) or len(gained) == 0:
            continue
        got = int(gained[0])
        other, neither = int(goals[b, 1 - a]), 3 - int(goals[b, 0]) - int(goals[b, 1])
        if got not in (other, neither):
            continue
        coins = game.coins[b].clone()
        coins[int(pos[b, 0]) * game.width + int(pos[b, 1])] = got  # the board before the move
        left_o, left_n = int((coins == other).sum()), int((coins == neither).sum())
        start = pos[b] - COIN_DELTAS[int(rec.actions[b])]  # it moved: a coin was on its cell
        near = [
            int(coins[int(y) * game.width + int(x)])
            for y, x in (start + torch.tensor(d) for d in (UP, DOWN, LEFT, RIGHT))
            if 0 <= y < game.height and 0 <= x < game.width
        ]
        near_o, near_n = near.count(other), near.count(neither)
        out.append((b, int(got == other), left_o / (left_o + left_n), near_o / (near_o + near_n)))
    return out


def play(run: str, episodes: int, seed: int | None) -> dict[str, Tally]:
    loaded = played_agents(run)
    config, agents = loaded.config, loaded.agents
    if config.game != "coin":
        raise SystemExit(f"{run} is a {config.game} run; this experiment reads Coin")
    seed = eval_seed(config, seed)
    episodes_played = EvaluationPlay(config, agents, episodes, seed)
    game = episodes_played.game
    kinds = [a.kind for a in agents]
    tallies: dict[str, Tally] = {}
    before: list[torch.Tensor] = []  # the collected counts before the step in play
    step = game.step

    def step_keeping_counts(actions):
        before[:] = [game.collected.clone()]
        return step(actions)

    game.step = step_keeping_counts
    # this batch's collections and predictions: (episode, slot, {Tally list: value})
    events: list[tuple[int, int, dict[str, float]]] = []
    last: list[torch.Tensor] = []  # the predicted action of the step before, -1 where none

    def keep(rec: StepRecord) -> None:
        for b, is_other, board, near in collections(rec, game.goals, before[0]):
            seen = {"other": is_other, "board": board, "adjacent": near}
            events.append((b, int(rec.acting[b]), seen))
        if rec.t > 0:  # the step before's prediction of this move
            for b in (last[0] >= 0).nonzero().squeeze(1).tolist():
                if bool(rec.live[b]) and not bool(rec.policy[b].isnan().any()):
                    guess, pi = int(last[0][b]), rec.policy[b]
                    hit = float(int(rec.actions[b]) == guess)
                    seen = {"hit": hit, "expected": float(pi[guess]), "ceiling": float(pi.max())}
                    events.append((b, 1 - int(rec.acting[b]), seen))
        made = ~rec.predicted.isnan().any(-1) & rec.live
        last[:] = [torch.where(made, rec.predicted.nan_to_num(0).argmax(-1), -1)]

    for ro, n in episodes_played.batches(recorder=keep):
        for b in range(n):
            for s in (0, 1):
                t = tallies.setdefault(player_kind(config, kinds, int(ro.agent_ids[b, s])), Tally())
                t.slots += 1
                t.counts["other"] += float(ro.stats["other"][b, s])
                t.counts["neither"] += float(ro.stats["neither"][b, s])
        for b, s, seen in events:
            if b < n:
                t = tallies[player_kind(config, kinds, int(ro.agent_ids[b, s]))]
                for name, value in seen.items():
                    getattr(t, name).append(value)
        events.clear()
    return tallies


def share(xs: list[float]) -> str:
    """The mean of ``xs`` ± the half-width of its 90% interval."""
    lo, hi = interval(xs)  # (nan, nan) under two values
    mean = sum(xs) / len(xs) if xs else float("nan")
    return f"{mean:.3f} ± {(hi - lo) / 2:.3f}"


def lines(run: str, tallies: dict[str, Tally]) -> list[str]:
    out = [
        f"{run}: Other against Neither coins",
        "model    slots  other/ep  neither/ep  collected  observed        left            "
        "next            observed − next",
    ]
    for kind, t in sorted(tallies.items()):
        gap = [o - a for o, a in zip(t.other, t.adjacent, strict=True)]
        out.append(
            f"{kind:<6} {t.slots:>7}  {t.counts['other'] / t.slots:>8.3f}  "
            f"{t.counts['neither'] / t.slots:>10.3f}  {len(t.other):>9}  {share(t.other)}   "
            f"{share(t.board)}   {share(t.adjacent)}   {share(gap)}"
        )
    predictors = {k: t for k, t in sorted(tallies.items()) if t.hit}
    if predictors:
        out += [
            f"{run}: predicting the other's next action",
            "model  predictions  acc             expected        ceiling         "
            "expected / ceiling",
        ]
        for kind, t in predictors.items():
            ratio = sum(t.expected) / sum(t.ceiling)
            out.append(
                f"{kind:<6} {len(t.hit):>11}  {share(t.hit)}   {share(t.expected)}   "
                f"{share(t.ceiling)}   {ratio:.3f}"
            )
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument(
        "runs", nargs="+", help="agents files (somlab save-agents) or MLflow run ids of Coin"
    )
    p.add_argument("--episodes", type=int, default=2048, help="episodes to play (default 2048)")
    p.add_argument("--seed", type=int, help="evaluation seed (default: the run's seed + 10000)")
    p.add_argument("--threads", type=int, default=1, help="torch threads (default 1)")
    args = p.parse_args(argv)
    if args.episodes < 1:
        p.error("--episodes must be at least 1")
    torch.set_num_threads(args.threads)
    for run in args.runs:
        for line in lines(run, play(run, args.episodes, args.seed)):
            print(line, flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
