"""SOM's goal inference on Coin: learning rate, number of steps, Gumbel temperature."""

MODEL = "som"


def space(trial) -> dict:
    return {
        "inference.lr": trial.suggest_float("inference.lr", 1e-3, 1.0, log=True),
        "inference.num_steps": trial.suggest_int("inference.num_steps", 1, 20),
        "inference.temperature": trial.suggest_float("inference.temperature", 0.1, 5.0, log=True),
    }
