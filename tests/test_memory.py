"""The memory bound (#32 item 6): the estimate of :mod:`somlab.memory` against the peak RSS
growth measured in a child process, and the refusal of a config this machine cannot hold by
``somlab train`` and ``somlab study`` (one line, exit 2, nothing written) and by every run's
trainer (``runs.build_trainer``: train, study trials and reproduce jobs alike)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from somlab import memory
from somlab.config import GAME_NAMES, LEARNED_MODELS, ConfigError, RunConfig, apply_overrides
from tests.cli_helpers import assert_one_line_error, run_somlab

MEASURE = """
import json, sys, tempfile, threading, time
from pathlib import Path
import psutil
from somlab import memory, tracking
from somlab.config import RunConfig, apply_overrides
from somlab.train import Trainer

spec = json.loads(sys.argv[1])
config = RunConfig(game=spec.pop("game"), model=spec.pop("model"), episodes=1)
config = apply_overrides(config, {"train.compile": "off", **spec})
batch = config.batch_size
config = apply_overrides(config, {"episodes": 2 * batch, "train.recipe_pretrain_episodes": 0,
                                  "train.log_every": batch, "train.checkpoint_every": batch})
folder = Path(tempfile.mkdtemp())
save = lambda state: tracking.save_atomically(state, folder / "latest.pt")
process = psutil.Process()
before = process.memory_info().rss
peak = [before]
running = [True]
def sample():
    while running[0]:
        peak[0] = max(peak[0], process.memory_info().rss)
        time.sleep(0.005)
watcher = threading.Thread(target=sample)
watcher.start()
Trainer(config, checkpoint=save).run()
running[0] = False
watcher.join()
print(json.dumps({"measured": peak[0] - before, "estimated": memory.estimate(config).total}))
"""
"""Two batches of ``config`` (compile off, a checkpoint after each) in a fresh process:
its peak resident memory while training (sampled every 5 ms) above its resident memory
just before the trainer is built, beside the estimate. Not ``ru_maxrss``: a transient
peak before the trainer exists (imports) would hide the trainer's own."""

SIZES = {
    "coin-nom-h512-b64": {"game": "coin", "model": "nom", "net.hidden_size": 512,
                          "train.batch_size": 64},
    "coin-som-default": {"game": "coin", "model": "som"},
    "coin-spp-h256-b256": {"game": "coin", "model": "spp", "net.hidden_size": 256,
                           "train.batch_size": 256},
    "coin-nom-dense-b512": {"game": "coin", "model": "nom", "train.batch_size": 512,
                            "train.sparse_observations": False},
    "recipe-som-b512": {"game": "recipe", "model": "som"},
    "door-som-b256": {"game": "door", "model": "som", "train.batch_size": 256},
}  # fmt: skip


@pytest.mark.slow
@pytest.mark.parametrize("spec", SIZES.values(), ids=SIZES.keys())
def test_the_estimate_is_within_a_factor_of_2_of_the_measured_peak(spec: dict) -> None:
    """A measurement, not a timing: the peak is what the kernel would have to find."""
    done = subprocess.run(
        [sys.executable, "-c", MEASURE, json.dumps(spec)],
        capture_output=True,
        text=True,
        timeout=600,
        env={"OMP_NUM_THREADS": "1", "PATH": "/usr/bin:/bin"},
        cwd=Path(__file__).parents[1],
    )
    assert done.returncode == 0, done.stderr
    sizes = json.loads(done.stdout.strip().splitlines()[-1])
    ratio = sizes["estimated"] / sizes["measured"]
    mb = {k: round(v / 2**20) for k, v in sizes.items()}
    print(f"{spec}: measured {mb['measured']} MB, estimated {mb['estimated']} MB")
    assert 0.5 <= ratio <= 2, f"estimated/measured = {ratio:.2f} ({mb})"


def test_parameters_are_counted_as_the_networks_have_them() -> None:
    from somlab.factories import build_agents, build_game, make_generator

    for game in GAME_NAMES:
        for model in LEARNED_MODELS:
            config = apply_overrides(RunConfig(game=game, model=model), {"net.hidden_size": 16})
            g = build_game(config, make_generator(config), batch_size=1)
            agent = build_agents(config, g, [model])[0]
            counted = memory.agent_parameters(model, g.obs_dim, g.num_goals, g.num_actions, 16)
            assert counted == sum(p.numel() for p in agent.parameters()), (game, model)


def test_every_default_config_fits_easily() -> None:
    """Every game and model at its defaults (kernels compiled, the longest budgets) needs
    less than a quarter of a modest 8 GB machine."""
    for game in GAME_NAMES:
        for model in LEARNED_MODELS:
            config = RunConfig(game=game, model=model, episodes=3_000_000)
            assert memory.estimate(config).total < 2 * 2**30, (game, model)
            memory.check_fits(config, available=8 * 2**30)


@pytest.mark.parametrize(
    "game, override",
    [
        ("coin", "net.hidden_size=1000000"),
        ("coin", "train.batch_size=100000000"),
        ("door", "game_options.door_pool_size=10000000"),
    ],
)
def test_a_config_too_big_for_the_machine_is_refused_by_train(
    game: str, override: str, tmp_path: Path
) -> None:
    done = run_somlab(tmp_path, "train", "--game", game, "--model", "nom", "--set", override)
    assert_one_line_error(done.returncode, done.stderr, "needs about ")
    assert " GB of memory (" in done.stderr and " available; lower " in done.stderr
    assert list(tmp_path.iterdir()) == []  # no store, no run, no artifact


def test_a_study_of_a_config_too_big_is_refused_before_any_trial(tmp_path: Path) -> None:
    done = run_somlab(tmp_path, "study", "a2c", "--trials", "1", "--set", "net.hidden_size=1000000")
    assert_one_line_error(done.returncode, done.stderr, "needs about ")
    assert list(tmp_path.iterdir()) == []  # no Optuna storage, no MLflow store


def test_every_runs_trainer_is_checked_before_it_allocates() -> None:
    """``runs.build_trainer`` builds the trainer of every training run (``somlab train``, a
    study's trial, a reproduce job): a config too big is a ConfigError there, before any
    network is allocated or MLflow run made."""
    from somlab.runs import build_trainer

    config = apply_overrides(RunConfig(game="coin", model="nom"), ["net.hidden_size=1000000"])
    with pytest.raises(ConfigError, match=r"needs about [\d,]+ GB of memory \(networks: "):
        build_trainer(config, None, lambda metrics, step: None, lambda state: None)


def test_the_message_names_what_to_lower() -> None:
    config = apply_overrides(RunConfig(game="door", model="som"), ["train.batch_size=2000000"])
    with pytest.raises(ConfigError) as refused:
        memory.check_fits(config, available=2**30)
    line = str(refused.value)
    assert "\n" not in line and "and this machine has 1.0 GB available" in line
    assert line.endswith("lower train.batch_size or net.hidden_size")
