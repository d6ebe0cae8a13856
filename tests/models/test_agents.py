"""The five model kinds as ``Agent``s, and SOM's initialisation from a pre-trained NOM."""

from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F

from somlab.models.agents import Agent
from tests.models import single_thread  # noqa: F401 (autouse fixture)

D, G, A, H = 30, 4, 6, 8


def trained_nom(seed: int = 0) -> Agent:
    """A NOM agent whose parameters (biases included) differ from any fresh initialisation."""
    nom = Agent("nom", D, G, A, H)
    gen = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for p in nom.parameters():
            p.add_(torch.randn(p.shape, generator=gen))
    return nom


def test_load_from_nom_copies_every_weight_and_keeps_z_other_columns():
    nom = trained_nom()
    som = Agent("som", D, G, A, H)
    fresh = {k: v.clone() for k, v in som.net.state_dict().items()}
    som.load_from_nom(nom)
    ours, theirs = som.net.state_dict(), nom.net.state_dict()
    assert set(ours) == set(theirs)
    for name, value in theirs.items():
        if name == "w_in.weight":
            assert ours[name].shape == (4 * H, D + 2 * G)
            torch.testing.assert_close(ours[name][:, : D + G], value, rtol=0, atol=0)
            # the z_other columns NOM lacks keep SOM's own (orthogonal) initialisation
            torch.testing.assert_close(ours[name][:, D + G :], fresh[name][:, D + G :])
        else:
            torch.testing.assert_close(ours[name], value, rtol=0, atol=0, msg=name)
    assert som.kind == "som"


def test_loaded_som_acts_like_nom_when_z_other_is_zero():
    nom = trained_nom(1)
    som = Agent("som", D, G, A, H)
    som.load_from_nom(nom)
    gen = torch.Generator().manual_seed(2)
    obs = torch.rand(5, D, generator=gen)
    z = F.one_hot(torch.randint(G, (5,), generator=gen), G).float()
    state = nom.net.initial_state(5)
    out_nom, st_nom = nom.net.step(obs, z, None, state)
    out_som, st_som = som.net.step(obs, z, torch.zeros(5, G), state)
    torch.testing.assert_close(out_som.logits, out_nom.logits)
    torch.testing.assert_close(out_som.value, out_nom.value)
    torch.testing.assert_close(st_som.h, st_nom.h)


def test_loaded_weights_are_not_shared_with_the_nom():
    nom = trained_nom(3)
    som = Agent("som", D, G, A, H)
    som.load_from_nom(nom)
    before = som.net.fc1.weight.detach().clone()
    with torch.no_grad():
        nom.net.fc1.weight.add_(1.0)
        nom.net.w_in.weight.add_(1.0)
    torch.testing.assert_close(som.net.fc1.weight, before, rtol=0, atol=0)


@pytest.mark.parametrize("target,source", [("tog", "nom"), ("som", "som"), ("som", "ipp")])
def test_load_from_nom_rejects_other_kinds(target: str, source: str):
    with pytest.raises(ValueError):
        Agent(target, D, G, A, H).load_from_nom(Agent(source, D, G, A, H))
