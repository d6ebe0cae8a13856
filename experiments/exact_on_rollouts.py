"""How far is SOM's inference from the best its own network allows? The exact posterior over
the other's goal, scored on a trained SOM run's own evaluation rollouts.

    SOMLAB_HOME=... .venv/bin/python experiments/exact_on_rollouts.py RUN_ID \
        [--episodes 2048] [--seed 0]

Plays ``--episodes`` evaluation episodes of the run, as ``somlab eval`` does (sampled
actions, no learning, the run's own inference driving its policy). On those same rollouts it
then computes, through the same network, the posterior that ``inference.method = "exact"``
keeps (:func:`somlab.rollout.exact_estimates`): a uniform prior and, on Coin, whose two goals
always differ, also a prior that excludes the observer's own goal. For each estimate it
prints the final-estimate accuracy (the share of SOM-observed episode slots whose estimate
after the other's last action is the other's goal: ``som/inference_acc``), with a 95%
interval, and the mean ``t_inf`` of the inferred ones. The difference between SOM's row and
the exact rows is what SOM's gradient steps leave on the table. ``--method sgd`` plays a run
trained with exact inference with SOM's SGD instead, so that both are scored on one network.
Nothing is logged.
"""

from __future__ import annotations

import argparse
import math
import sys

import torch

from somlab import tracking
from somlab.backend.records import InferenceSettings
from somlab.config import INFERENCE_METHODS
from somlab.evaluate import eval_config
from somlab.factories import build_game, draw_agent_ids, make_generator
from somlab.metrics import inference_outcome, som_slots
from somlab.rollout import exact_estimates, play_batch


def outcome(ro, kinds: list[str]) -> tuple[list[bool], list[int]]:
    """Per SOM-observed episode slot: inferred or not, and t_inf of the inferred ones."""
    inferred, t_infs = [], []
    for s in som_slots(ro, kinds):
        has, inf, t_inf = inference_outcome(ro, s)
        inferred += inf[has].tolist()
        t_infs += t_inf[inf].tolist()
    return inferred, t_infs


def summary(name: str, inferred: list[bool], t_infs: list[int]) -> str:
    n = len(inferred)
    p = sum(inferred) / n
    half = 1.96 * math.sqrt(p * (1 - p) / n)
    t = sum(t_infs) / len(t_infs) if t_infs else math.nan
    return f"{name:<28} {p:8.3f}  [{p - half:.3f}, {p + half:.3f}]  {t:8.2f}  {n:6d}"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("run_id", help="a finished or checkpointed SOM training run")
    parser.add_argument("--episodes", type=int, default=2048, help="evaluation episodes")
    parser.add_argument("--seed", type=int, default=0, help="evaluation seed")
    parser.add_argument(
        "--method",
        choices=INFERENCE_METHODS,
        help="the inference that plays the rollouts (default: the run's own); e.g. sgd on a "
        "run trained with exact inference, to compare the two on one network",
    )
    args = parser.parse_args(argv)
    if args.episodes < 1:
        print(f"--episodes must be >= 1, got {args.episodes}", file=sys.stderr)
        return 2
    try:
        loaded = tracking.load_run(args.run_id)
        config = eval_config(loaded.config, args.seed)
        if args.method:
            config.inference.method = args.method
    except (tracking.RunNotFound, tracking.StoreError, ValueError) as err:
        print(err, file=sys.stderr)
        return 2
    agents, kinds = loaded.agents, [a.kind for a in loaded.agents]
    if "som" not in kinds:
        print(f"run {args.run_id} has no SOM agent (models: {sorted(set(kinds))})", file=sys.stderr)
        return 2
    if config.train.threads:  # 0: PyTorch's default
        torch.set_num_threads(config.train.threads)
    generator = make_generator(config)
    game = build_game(config, generator, overlap=True, batch_size=min(config.batch_size, 1024))
    inference = InferenceSettings.from_config(config, args.episodes)
    priors = {"exact, uniform prior": False}
    if config.game == "coin":
        priors["exact, goals differ"] = True
    rows = {f"SOM ({inference.method}, the run's)": ([], [])}
    rows.update({name: ([], []) for name in priors})
    played = 0
    for a in agents:
        a.eval()
    with torch.no_grad():
        while played < args.episodes:
            ids = draw_agent_ids(config, game.batch_size, generator, game.device)
            sparse = config.train.sparse_observations
            ro = play_batch(game, agents, ids, generator, inference, sparse_obs=sparse)
            n = min(game.batch_size, args.episodes - played)
            keep = torch.arange(game.batch_size) < n
            ro.step_valid &= keep[None, :]  # drop the last batch's extra episodes
            for name, (inferred, t_infs) in rows.items():
                if name in priors:
                    ro.estimate = exact_estimates(
                        ro, agents, game.num_goals, distinct_goals=priors[name]
                    )
                got = outcome(ro, kinds)
                inferred += got[0]
                t_infs += got[1]
            played += n
            print(f"\r{played}/{args.episodes} episodes", end="", file=sys.stderr, flush=True)
    print(file=sys.stderr)
    print(
        f"run {args.run_id} ({config.game}, {loaded.config.model}, seed {loaded.config.seed}),"
        f" {args.episodes} evaluation episodes, seed {args.seed}"
    )
    print(f"{'estimate':<28} {'accuracy':>8}  {'95% interval':<14}  {'t_inf':>8}  {'slots':>6}")
    for name, (inferred, t_infs) in rows.items():
        print(summary(name, inferred, t_infs))
    return 0


if __name__ == "__main__":
    sys.exit(main())
