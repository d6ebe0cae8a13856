"""The actor-critic update: learning rate, batch size, entropy coefficient (any game/model)."""

MODEL = "nom"


def space(trial) -> dict:
    return {
        "train.lr": trial.suggest_float("train.lr", 1e-4, 3e-3, log=True),
        "train.batch_size": trial.suggest_categorical("train.batch_size", [32, 64, 128, 256]),
        "train.entropy_coef": trial.suggest_float("train.entropy_coef", 1e-3, 0.1, log=True),
    }
