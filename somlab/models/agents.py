"""The five models of SPEC §2 as one ``Agent`` module with a ``kind``.

| kind | f_self input ``z_b``                      | model of the other                       |
| som  | onehot(argmax z̃_other)                     | goal inference through its own network   |
| tog  | onehot(true other goal)                    | none (upper bound)                        |
| nom  | —                                          | none                                      |
| ipp  | —                                          | linear head predicting the other's action |
| spp  | hidden state of a separate opponent LSTM   | the opponent LSTM predicts the action     |

All share SOM's policy architecture (:class:`PolicyNetwork`).
"""

from __future__ import annotations

from torch import nn

from somlab.config import LEARNED_MODELS
from somlab.models.network import PolicyNetwork

MODEL_KINDS = LEARNED_MODELS


class Agent(nn.Module):
    """One learning agent: its policy network (and SPP's opponent network)."""

    def __init__(
        self, kind: str, obs_dim: int, num_goals: int, num_actions: int, hidden: int
    ) -> None:
        super().__init__()
        if kind not in MODEL_KINDS:
            raise ValueError(f"unknown model kind {kind!r}; choose one of {MODEL_KINDS}")
        self.kind = kind
        self.num_goals = num_goals
        other_dim = {"som": num_goals, "tog": num_goals, "nom": 0, "ipp": 0, "spp": hidden}[kind]
        self.net = PolicyNetwork(
            obs_dim, num_goals, other_dim, num_actions, hidden, predict_other=kind == "ipp"
        )
        # SPP (after He et al. 2016): a separate network of the same architecture taking
        # (s, z_self); its policy head is the prediction of the other's next action.
        self.opponent_net = (
            PolicyNetwork(obs_dim, num_goals, 0, num_actions, hidden) if kind == "spp" else None
        )

    @property
    def predicts_actions(self) -> bool:
        return self.kind in ("ipp", "spp")

    def load_from_nom(self, nom: Agent) -> None:
        """SOM initialised from a pre-trained NOM (Recipe, paper §4.2).

        Every weight is copied; the LSTM input columns of the z_other slot, which NOM lacks,
        keep their fresh orthogonal initialisation (as a NOM with a zero z_other input would
        have left them).
        """
        if self.kind != "som" or nom.kind != "nom":
            raise ValueError("load_from_nom initialises a SOM agent from a NOM agent")
        ours, theirs = self.net.state_dict(), nom.net.state_dict()
        for name, value in theirs.items():
            if name == "w_in.weight":
                ours[name][:, : value.shape[1]] = value
            else:
                ours[name] = value.clone()
        self.net.load_state_dict(ours)
