"""Does the trained SOM policy use its estimate? (issue #29, item 4.) Plays a trained run's
networks under each of the evaluation-time options of what SOM's policy is fed as the other's
goal (:data:`somlab.config.POLICY_ESTIMATES`; only "inferred" is the paper's) and prints the
game's score and SOM's inference accuracy under each, on the same evaluation seed. Writes
nothing; logs no run.

    .venv/bin/python experiments/estimate_ablation.py RUN_ID --episodes 1000
    .venv/bin/python experiments/estimate_ablation.py agents/coin-som-s0.pt   # somlab save-agents

A policy that uses its estimate scores higher with the true goal than with a wrong one; one
that ignores it scores the same under every option. The last line says what the policy is fed
before any evidence: under "inferred" a first mover's first turn is fed goal 0 (the argmax
of the flat 1/K estimate), which is the other's goal only where that happens to be goal 0;
"uniform-start" feeds 1/K there instead.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from somlab.config import POLICY_ESTIMATES  # noqa: E402
from somlab.evaluate import eval_seed, evaluate  # noqa: E402
from somlab.runs import played_agents  # noqa: E402

SCORE = {"coin": "eval/reward", "recipe": "eval/recipe/win", "door": "eval/door/success"}
"""The score of each game's figure (Recipe: slot 0's win rate, the model's slot)."""


def step0(trace: list[dict]) -> tuple[int, float, float]:
    """Over SOM slots that moved first: how many, the fraction fed goal 0 on their first
    turn, and the fraction whose other's goal is 0."""
    first = [r for r in trace if r.get("policy_inputs") and r["first_mover"] == r["slot"]]
    if not first:
        return 0, float("nan"), float("nan")
    fed0 = sum(r["policy_inputs"][0] == 0 for r in first) / len(first)
    goal0 = sum(r["other_goal"] == 0 for r in first) / len(first)
    return len(first), fed0, goal0


def ablation(run: str, episodes: int, seed: int | None, modes: list[str]) -> list[str]:
    """The printed lines: one table row per option, then the step-0 line."""
    loaded = played_agents(run)
    config, agents = loaded.config, loaded.agents
    if not any(a.kind == "som" for a in agents):
        raise SystemExit(f"{run} has no SOM agent ({', '.join(a.kind for a in agents)})")
    seed = eval_seed(config, seed)
    key = SCORE[config.game]
    lines = [
        f"{config.run_name} ({config.game}), {episodes} episodes, seed {seed}",
        "",
        f"| fed as the other's goal | {key} | eval/som/inference_acc |",
        "| --- | --- | --- |",
    ]
    traces = {}
    for mode in modes:
        metrics, traces[mode] = evaluate(config, agents, episodes, seed, estimate=mode)
        acc = metrics.get("eval/som/inference_acc", float("nan"))
        label = f"{mode} (the paper's)" if mode == "inferred" else mode
        lines.append(f"| {label} | {metrics[key]:.4f} | {acc:.4f} |")
    if "inferred" in traces:
        n, fed0, goal0 = step0(traces["inferred"])
        lines += [
            "",
            f"step 0 (inferred): {n} SOM first movers; {fed0:.3f} of them were fed goal 0 on "
            f"their first turn, whose other's goal is 0 in {goal0:.3f}",
        ]
    return lines


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("run", help="an MLflow run id of a trained SOM run, or an agents file")
    p.add_argument("--episodes", type=int, default=1000, help="episodes per option")
    p.add_argument("--seed", type=int, default=None, help="default: the run's seed + 10000")
    p.add_argument(
        "--modes", default=",".join(POLICY_ESTIMATES), help="comma-separated (default: all)"
    )
    args = p.parse_args(argv)
    modes = [m for m in args.modes.split(",") if m]
    bad = [m for m in modes if m not in POLICY_ESTIMATES]
    if bad or args.episodes < 1:
        p.error(f"--modes from {', '.join(POLICY_ESTIMATES)}; --episodes >= 1")
    print("\n".join(ablation(args.run, args.episodes, args.seed, modes)))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
