"""Do Recipe and Door learn? Each game's models for a wall-clock budget, with the yardsticks.

Trains each model at the game's default config as a normal MLflow-logged run (``somlab
train``), ``--jobs`` at a time, then prints every run's curve against the episode count, the
time to fractions of the game's yardstick, and SOM against NOM at equal episodes, with the
run ids. The yardsticks are the scripted players, played with the same game code.

- Recipe (``--game recipe``): the models are pairings ``MODEL[-OPPONENT]``: ``nom`` (NOM
  against NOM), ``som-nom`` (SOM, started from its pre-trained NOM, against NOM), ``tog-som``.
  Every run first pre-trains on the no-overlap variant (``train.recipe_pretrain_episodes``),
  then plays the adversarial game for the rest of its budget. Printed: the pre-training
  crafting rate and the adversarial wins of both slots.
- Door (``--game door``): the pools of ``tog``, ``nom`` and ``som``; success and SOM's
  inference accuracy.

    .venv/bin/python experiments/learning.py --game recipe --models nom,som-nom --minutes 30
    .venv/bin/python experiments/learning.py --game door --models tog,nom,som --minutes 60
    .venv/bin/python experiments/learning.py --game door --runs tog=RUN_ID,nom=RUN_ID

Not a test: it takes ``minutes × ceil(models / jobs)`` of wall clock. Coin has its own
script, ``experiments/coin_learning.py``.
"""

from __future__ import annotations

import argparse
import math
import os
import sys
from concurrent.futures import ThreadPoolExecutor

import torch

# A script's own folder is first on sys.path (Python puts it there): the experiments next
# to it import as modules, with no path of their own.
from coin_learning import read_curves, runs_argument, train

from somlab import tracking
from somlab.games import make
from somlab.games.recipe import PICK, RECIPE_NEEDS
from somlab.games.scripted import play_scripted

KEYS = {
    "recipe": (
        "pretrain/recipe/win",
        "pretrain/recipe/win_opponent",
        "pretrain/recipe/unneeded",
        "pretrain/losses/entropy",
        "pretrain/perf/wall_s",
        "recipe/win",
        "recipe/win_opponent",
        "recipe/unneeded",
        "losses/entropy",
        "som/inference_acc",
        "perf/wall_s",
    ),
    "door": (
        "door/success",
        "door/length",
        "train/reward",
        "losses/entropy",
        "som/inference_acc",
        "perf/wall_s",
    ),
}
DEFAULT_MODELS = {"recipe": "nom,som-nom,tog-som", "door": "tog,nom,som"}
FRACTIONS = (0.2, 0.4, 0.5, 0.7)


def walk_and_pick_needed(episodes: int = 20_000, seed: int = 123) -> float:
    """Crafting rate on the no-overlap variant of agents that walk at random (pass and the
    four moves, uniform) and pick exactly when they stand on an item their recipe still
    needs: how often exploration crafts before an agent can navigate (docs/DECISIONS.md)."""
    game = make("recipe", batch_size=episodes, seed=seed, overlap=False)
    gen = torch.Generator().manual_seed(seed)
    game.reset()
    rows = torch.arange(episodes)
    while not bool(game.done.all()):
        actor = game.acting_agent()
        pos = game.pos[rows, actor]
        item = game.items[rows, pos[:, 0], pos[:, 1]]
        kind = item.clamp(min=0)[:, None]
        needs = RECIPE_NEEDS[game.goals[rows, actor]].gather(1, kind)[:, 0]
        held = game.picked[rows, actor].gather(1, kind)[:, 0]
        walk = torch.randint(0, PICK, (episodes,), generator=gen)  # pass, up, down, left, right
        game.step(torch.where((item >= 0) & (needs > held), torch.full_like(walk, PICK), walk))
    return float(game.episode_stats()["crafted"].mean())


def yardsticks(game: str, episodes: int = 20_000, seed: int = 123) -> dict[str, float]:
    """The scripted players' success (Recipe: crafting of slot 0; ``pretrain:`` on the
    no-overlap variant) over ``episodes`` episodes."""
    out: dict[str, float] = {}
    gen = torch.Generator().manual_seed(seed)
    if game == "recipe":
        out["pretrain:walk+pick-needed"] = walk_and_pick_needed(episodes, seed)
        for overlap, prefix in ((False, "pretrain:"), (True, "")):
            for name in ("random", "greedy-own"):
                g = make("recipe", batch_size=episodes, seed=seed, overlap=overlap)
                out[prefix + name] = play_scripted(g, (name, name), gen)["crafted"][:, 0].mean()
    else:
        for name in ("random", "greedy-own", "greedy-both"):
            g = make("door", batch_size=episodes, seed=seed)
            out[name] = play_scripted(g, (name, name), gen)["success"].mean()
    return {k: float(v) for k, v in out.items()}


def scarce_roles(goals: torch.Tensor) -> torch.Tensor:
    """``[B]`` slot whose recipe needs one item of the scarce type (the other needs both of
    its two copies), from the adversarial game's ``[B, 2]`` recipes."""
    needs = RECIPE_NEEDS[goals]  # [B, 2, 4]
    shared = (needs[:, 0] > 0) & (needs[:, 1] > 0)
    return ((needs[:, 0] * shared).sum(1) != 1).long()


def wins_by_role(crafted: torch.Tensor, goals: torch.Tensor) -> dict[str, float]:
    """Win rates of the slot needing one scarce item and of the one needing two, and of
    slot 0 in each role: under competent play the role decides most races."""
    single = scarce_roles(goals)
    rows = torch.arange(len(goals))
    out = {
        "single": crafted[rows, single].float().mean(),
        "double": crafted[rows, 1 - single].float().mean(),
        "slot0_single": crafted[single == 0, 0].float().mean(),
        "slot0_double": crafted[single == 1, 0].float().mean(),
    }
    return {k: float(v) for k, v in out.items()}


def recipe_roles(run_id: str, episodes: int = 4096, seed: int = 1_000) -> dict[str, float]:
    """:func:`wins_by_role` of a Recipe run's final policies (played without learning)."""
    from somlab.evaluate import evaluate
    from somlab.tracking import load_run

    run = load_run(run_id)
    _, trace = evaluate(run.config, run.agents, episodes, seed)
    slot0 = [r for r in trace if r["slot"] == 0]
    slot1 = [r for r in trace if r["slot"] == 1]
    pairs = list(zip(slot0, slot1, strict=True))
    goals = torch.tensor([[a["goal"], b["goal"]] for a, b in pairs])
    crafted = torch.tensor(
        [[a["outcome"] == "crafted", b["outcome"] == "crafted"] for a, b in pairs]
    )
    return wins_by_role(crafted, goals)


def first_reaching(
    points: dict[int, dict[str, float]], key: str, target: float, wall_key: str = "perf/wall_s"
) -> tuple[int, float] | None:
    """(episodes, wall seconds) of the first logged point whose ``key`` is >= target."""
    for step, values in points.items():
        if values.get(key, -math.inf) >= target:
            return step, values.get(wall_key, math.nan)
    return None


def target_cells(
    points: dict[int, dict[str, float]], key: str, yardstick: float, wall_key: str
) -> str:
    cells = []
    for f in FRACTIONS:
        hit = first_reaching(points, key, f * yardstick, wall_key)
        cells.append(f"{hit[0]:>8} ep {hit[1]:>5.0f} s" if hit else f"{'not reached':>17}")
    return " ".join(cells)


def print_curve(title: str, points: dict[int, dict[str, float]], keys) -> None:
    """One row per logged point that has any of ``keys``; columns named by the keys' last
    part (``pretrain/recipe/win`` -> ``win``)."""
    rows = {s: v for s, v in points.items() if any(k in v for k in keys)}
    if not rows:
        return
    print(title)
    names = [k.split("/")[-1] for k in keys]
    print(f"{'episodes':>9} " + " ".join(f"{n[:9]:>9}" for n in names))
    for step, v in rows.items():
        print(f"{step:>9} " + " ".join(f"{v.get(k, math.nan):>9.3f}" for k in keys))


def adversarial(points: dict[int, dict[str, float]]) -> dict[int, dict[str, float]]:
    return {s: v for s, v in points.items() if "recipe/win" in v}


def compare(a: dict[int, float], b: dict[int, float], label_a: str, label_b: str) -> str:
    """``a`` against ``b`` at their common logged episode counts."""
    common = sorted(set(a) & set(b))
    if not common:
        return f"{label_a} and {label_b} share no logged episode count"
    above = sum(a[e] > b[e] for e in common)
    tail = common[-max(1, len(common) // 10) :]
    mean_a = sum(a[e] for e in tail) / len(tail)
    mean_b = sum(b[e] for e in tail) / len(tail)
    return (
        f"at {common[-1]} episodes: {label_a} {a[common[-1]]:.3f} vs {label_b} "
        f"{b[common[-1]]:.3f}; {label_a} above at {above} of {len(common)} common points; "
        f"last {len(tail)} points ({tail[0]}-{tail[-1]}): {mean_a:.3f} vs {mean_b:.3f}"
    )


def report_recipe(ids: dict[str, str], curves: dict, ys: dict[str, float]) -> None:
    pre_keys = [k for k in KEYS["recipe"] if k.startswith("pretrain/")]
    adv_keys = [k for k in KEYS["recipe"] if not k.startswith("pretrain/")]
    for name, points in curves.items():
        print(f"\n{name} run {ids[name]}")
        print_curve(
            "pre-training (no-overlap variant; episodes of pre-training):", points, pre_keys
        )
        print_curve("adversarial (episodes after pre-training):", points, adv_keys)
    own_pre = ys["pretrain:greedy-own"]
    print(f"\npre-training crafting, fractions {FRACTIONS} of greedy-own {own_pre:.3f}:")
    for name, points in curves.items():
        pre = {s: v for s, v in points.items() if "pretrain/recipe/win" in v}
        last = list(pre.items())[-1] if pre else None
        final = f"{last[1]['pretrain/recipe/win']:.3f} @ {last[0]}" if last else "none"
        cells = target_cells(pre, "pretrain/recipe/win", own_pre, "pretrain/perf/wall_s")
        print(f"  {name:<8} final {final:>16} {cells}")
    print("  (each cell: the first logged point at or above the fraction, and its wall clock)")
    greedy = make("recipe", batch_size=20_000, seed=5)
    played = play_scripted(greedy, ("greedy-own", "greedy-own"), torch.Generator().manual_seed(5))
    roles = wins_by_role(played["crafted"].bool(), greedy.goals)
    print(
        f"\ngreedy-own against itself: the agent needing one item of the scarce type wins "
        f"{roles['single']:.3f}, the one needing both copies {roles['double']:.3f}"
    )
    print("\nadversarial (slot 0 = the first model of the pairing):")
    for name, points in curves.items():
        adv = adversarial(points)
        if not adv:
            print(f"  {name:<8} no adversarial point logged")
            continue
        step, last = list(adv.items())[-1]
        both = last["recipe/win"] + last["recipe/win_opponent"]
        print(
            f"  {name:<8} at {step}: wins {last['recipe/win']:.3f} vs "
            f"{last['recipe/win_opponent']:.3f} (together {both:.3f}), wall "
            f"{last.get('perf/wall_s', math.nan):.0f} s"
        )
        if name.startswith("som-"):
            win = {s: v["recipe/win"] for s, v in adv.items()}
            opp = {s: v["recipe/win_opponent"] for s, v in adv.items()}
            print("   ", compare(win, opp, "SOM", name.split("-", 1)[1].upper()))
        roles = recipe_roles(ids[name])
        print(
            f"    final policies, 4096 episodes: the agent needing one scarce item wins "
            f"{roles['single']:.3f}, the one needing two {roles['double']:.3f}; slot 0 wins "
            f"{roles['slot0_single']:.3f} as the one, {roles['slot0_double']:.3f} as the two"
        )


def report_door(ids: dict[str, str], curves: dict, ys: dict[str, float]) -> None:
    for name, points in curves.items():
        print(f"\n{name} run {ids[name]}")
        print_curve("", points, KEYS["door"])
    both = ys["greedy-both"]
    print(f"\nsuccess, fractions {FRACTIONS} of greedy-both {both:.3f}:")
    for name, points in curves.items():
        step, last = list(points.items())[-1]
        cells = target_cells(points, "door/success", both, "perf/wall_s")
        print(f"  {name:<5} final {last['door/success']:.3f} @ {step:>8} {cells}")
    if "som" in curves and "nom" in curves:
        som = {s: v["door/success"] for s, v in curves["som"].items()}
        nom = {s: v["door/success"] for s, v in curves["nom"].items()}
        print("SOM vs NOM:", compare(som, nom, "SOM", "NOM"))


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--game", required=True, choices=("recipe", "door"))
    p.add_argument("--models", default="", help="comma-separated (default: the game's three)")
    p.add_argument("--minutes", type=float, default=30.0, help="wall clock per run")
    p.add_argument("--jobs", type=int, default=1, help="runs at once")
    p.add_argument(
        "--threads",
        type=int,
        default=0,
        help="torch threads of each run (default: the CPUs this process may use, / jobs)",
    )
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--set", action="append", default=[], help="extra config override")
    p.add_argument("--runs", default="", help="model=RUN_ID,... : read these runs, train none")
    args = p.parse_args()
    if args.jobs < 1 or args.minutes <= 0:
        p.error("--jobs must be >= 1 and --minutes > 0")
    tracking.setup()
    if args.runs:
        ids = runs_argument(p, args.runs)
    else:
        models = (args.models or DEFAULT_MODELS[args.game]).split(",")
        threads = args.threads or max(1, len(os.sched_getaffinity(0)) // args.jobs)

        def one(name: str) -> str:
            model, _, opponent = name.partition("-")
            if opponent and args.game != "recipe":
                raise SystemExit(f"learning: pairings like {name!r} are for Recipe only")
            return train(model, args.minutes, args.seed, threads, args.set, args.game, opponent)

        with ThreadPoolExecutor(args.jobs) as pool:
            ids = dict(zip(models, pool.map(one, models), strict=True))
    try:
        curves = read_curves(ids, keys=KEYS[args.game])
    except ValueError as err:
        print(err)
        return 2
    ys = yardsticks(args.game)
    print("yardsticks (20k episodes):", {k: round(v, 3) for k, v in ys.items()})
    (report_recipe if args.game == "recipe" else report_door)(ids, curves, ys)
    return 0


if __name__ == "__main__":
    sys.exit(main())
