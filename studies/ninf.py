"""The paper's Figure 7 as a grid: 1, 5, 10, 20 inference steps (SOM; game by --game).

Each trial runs one grid point, least-run first; a point's repetitions use seeds 0, 1, ...
(``--trials 8``: every point with two seeds)."""

from somlab.config import NINF_STEPS

MODEL = "som"
GRID = {"inference.num_steps": list(NINF_STEPS)}


def space(trial) -> dict:
    return {
        "inference.num_steps": trial.suggest_categorical(
            "inference.num_steps", GRID["inference.num_steps"]
        )
    }
