"""Building a run from its config (somlab/factories.py): agents from a checkpoint, with the
network dimensions it stores or, for a checkpoint written before they were stored, those of
the config's game."""

from __future__ import annotations

import pytest
import torch

from somlab import factories
from somlab.factories import NetworkDims, build_game, load_agents, make_generator
from somlab.train import Trainer
from tests.test_train import tiny


def _same_weights(a, b) -> bool:
    return all(
        len(x.state_dict()) == len(y.state_dict())
        and all(torch.equal(v, y.state_dict()[k]) for k, v in x.state_dict().items())
        for x, y in zip(a, b, strict=True)
    )


@pytest.mark.parametrize(("game", "model"), [("coin", "som"), ("door", "spp"), ("recipe", "ipp")])
def test_a_checkpoint_stores_the_dims_and_loads_without_building_a_game(game, model, monkeypatch):
    trainer = Trainer(tiny(game, model, **{"game_options.frame": "absolute"}))
    state = trainer.state_dict()
    played = build_game(trainer.config, make_generator(trainer.config))
    assert state["net_dims"] == NetworkDims.of(played, trainer.config)._asdict()

    def no_game(*args, **kwargs):
        raise AssertionError("load_agents built a game")

    monkeypatch.setattr(factories, "build_game", no_game)
    assert _same_weights(load_agents(state, trainer.config), trainer.agents)


def test_a_checkpoint_without_dims_loads_from_the_configs_game():
    trainer = Trainer(tiny("door", "som"))
    state = trainer.state_dict()
    del state["net_dims"]  # as written before the dimensions were stored
    assert _same_weights(load_agents(state, trainer.config), trainer.agents)
