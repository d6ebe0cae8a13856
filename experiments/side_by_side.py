"""How fast one training run goes beside another on this machine: Door beside Door, beside
Coin, beside Recipe, and alone. The reproduction's queue runs its jobs two at a time in its
order (Coin, then Door, then Recipe), so what a job's neighbour costs it is what the queue's
wall-clock pays.

    .venv/bin/python experiments/side_by_side.py --target door:ipp \\
        --beside none,door:ipp,coin:som,recipe:som --episodes 8192 --repeats 2

A cell trains the target (``somlab train``, one thread, a ``SOMLAB_HOME`` of its own) while
its companion, started a few seconds before it in a process of its own (one thread, a budget
it does not finish), trains beside it, stopped once the target ends. The target's rate is
the median of its logged interval rates (``perf/interval_episodes_per_s``, every
``--log-every`` episodes) after the first, which holds its start-up. The cells run in turn,
``--repeats`` rounds, so that the machine's drift falls on all of them; the table gives each
cell's rates, their median and its ratio to the target alone. A Recipe model plays NOM and
starts with its pre-training, which trains as the rest does. Run it on an otherwise quiet
machine (stop or pause a queue first): anything else running is a third neighbour.

Writes nothing in the repository (the stores are in a temporary folder, removed at the
end); exit status 2 with one line on bad input. Not a test: a cell takes 20-60 s.
"""

from __future__ import annotations

import argparse
import signal
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from experiments.driver import child_env  # noqa: E402

GAMES = ("coin", "recipe", "door")
MODELS = ("som", "tog", "nom", "ipp", "spp")
START_S = 6.0
"""Seconds a companion gets to import and start training before the target starts."""


def spec(text: str) -> tuple[str, str] | None:
    """``game:model`` -> (game, model); ``none`` -> None; ValueError otherwise."""
    if text == "none":
        return None
    game, _, model = text.partition(":")
    if game not in GAMES or model not in MODELS:
        raise ValueError(
            f"expected none or GAME:MODEL (games {GAMES}, models {MODELS}), got {text!r}"
        )
    return game, model


def train_argv(game: str, model: str, episodes: int, log_every: int) -> list[str]:
    argv = ["train", "--game", game, "--model", model, "--seed", "7", "--episodes", str(episodes)]
    if game == "recipe":
        argv += ["--opponent", "nom"]
    sets = [f"train.log_every={log_every}", f"train.checkpoint_every={10 * episodes}"]
    for item in [*sets, "train.threads=1"]:
        argv += ["--set", item]
    return argv


def start(argv: list[str], home: Path) -> subprocess.Popen:
    home.mkdir(parents=True, exist_ok=True)
    env = child_env(home)
    return subprocess.Popen(
        [sys.executable, "-m", "somlab.cli", *argv],
        cwd=home,
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )


def rates_of(home: Path, output: str) -> list[float]:
    """The target's logged interval rates after its first, from its store."""
    from mlflow.tracking import MlflowClient

    run_id = next(
        line.split()[-1] for line in reversed(output.splitlines()) if line.startswith("run id:")
    )
    client = MlflowClient(f"sqlite:///{home / 'mlflow.db'}")
    history = client.get_metric_history(run_id, "perf/interval_episodes_per_s")
    return [m.value for m in sorted(history, key=lambda m: m.step)][1:]


def cell(
    target: tuple[str, str], beside: tuple[str, str] | None, args: argparse.Namespace, root: Path
) -> list[float]:
    name = "none" if beside is None else ":".join(beside)
    companion = None
    if beside is not None:
        companion = start(train_argv(*beside, 10**8, 10**7), root / f"beside-{name}")
        time.sleep(START_S)
    home = root / f"target-{time.monotonic_ns()}"
    proc = start(train_argv(*target, args.episodes, args.log_every), home)
    output, _ = proc.communicate()
    if companion is not None:
        companion.send_signal(signal.SIGKILL)
        companion.wait()
    if proc.returncode != 0:
        raise RuntimeError(f"the target exited {proc.returncode}:\n{output[-2000:]}")
    return rates_of(home, output)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--target", default="door:ipp", help="GAME:MODEL to time (default door:ipp)")
    p.add_argument(
        "--beside",
        default="none,door:ipp,coin:som,recipe:som",
        help="comma-separated companions, GAME:MODEL or none (default none,door:ipp,coin:som,"
        "recipe:som)",
    )
    p.add_argument("--episodes", type=int, default=8192, help="the target's (default 8192)")
    p.add_argument("--log-every", type=int, default=1024, help="default 1024")
    p.add_argument("--repeats", type=int, default=2, help="rounds over the cells (default 2)")
    args = p.parse_args(argv)
    try:
        target = spec(args.target)
        if target is None:
            raise ValueError("--target cannot be none")
        companions = [spec(x) for x in args.beside.split(",")]
    except ValueError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    if args.repeats < 1 or args.log_every < 1 or args.episodes < 3 * args.log_every:
        print(
            "error: --repeats must be >= 1 and --episodes at least 3 x --log-every",
            file=sys.stderr,
        )
        return 2
    rates: dict[str, list[float]] = {}
    with tempfile.TemporaryDirectory(prefix="side-by-side-") as tmp:
        for round_ in range(1, args.repeats + 1):
            for beside in companions:
                name = "alone" if beside is None else "beside " + ":".join(beside)
                got = cell(target, beside, args, Path(tmp))
                rates.setdefault(name, []).append(statistics.median(got))
                print(
                    f"round {round_}: {':'.join(target)} {name}: {rates[name][-1]:.0f} ep/s",
                    flush=True,
                )
    alone = statistics.median(rates["alone"]) if "alone" in rates else None
    print(
        f"\n{':'.join(target)}, {args.episodes:,} episodes, one thread; episodes/s (median of "
        "its interval rates after the first), per round"
    )
    print(f"{'cell':<24}{'rounds':>20}{'median':>9}{'to alone':>10}")
    for name, values in rates.items():
        median = statistics.median(values)
        ratio = f"{median / alone:.2f}" if alone else "-"
        per = ", ".join(f"{v:.0f}" for v in values)
        print(f"{name:<24}{per:>20}{median:>9.0f}{ratio:>10}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
