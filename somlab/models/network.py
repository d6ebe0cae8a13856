"""The policy network shared by all five models (SPEC §1, paper §3).

``f(s, z_a, z_b; θ) -> (π, V)``: an LSTM cell, two fully connected layers with ELU, then a
softmax policy head and a linear value head (all non-output layers shared); optionally a
linear head predicting the other agent's next action (IPP) — an extra output layer, so the
trunk is still shared. Weights are (semi-)orthogonal, biases zero.

The LSTM's input projection is one matrix over ``[s, z_a, z_b]``. Gate order is PyTorch's
(i, f, g, o).
:mod:`somlab.models.pool` runs the same network for several agents at once (stacked weights).
"""

from __future__ import annotations

from typing import NamedTuple

import torch
import torch.nn.functional as F
from torch import nn


class LSTMState(NamedTuple):
    h: torch.Tensor  # [N, H]
    c: torch.Tensor  # [N, H]


class NetOutput(NamedTuple):
    logits: torch.Tensor  # [..., A] policy logits
    value: torch.Tensor  # [...] state value
    pred_logits: torch.Tensor | None  # [..., A] other's next action (IPP) or None


def lstm_update(gates: torch.Tensor, c: torch.Tensor) -> LSTMState:
    """The LSTM state update from the summed gate pre-activations ``[..., 4H]`` (i, f, g, o)
    and the previous cell state ``[..., H]``; shared by every formulation of the cell."""
    i, f, g, o = gates.chunk(4, dim=-1)
    c_new = torch.sigmoid(f) * c + torch.sigmoid(i) * torch.tanh(g)
    return LSTMState(torch.sigmoid(o) * torch.tanh(c_new), c_new)


def _init(module: nn.Linear) -> nn.Linear:
    nn.init.orthogonal_(module.weight)
    nn.init.zeros_(module.bias)
    return module


class PolicyNetwork(nn.Module):
    """``f(s, z_a, z_b)``; ``z_a`` is the first goal slot, ``z_b`` the second.

    obs_dim, goal_dim (size of ``z_a``), other_dim (size of ``z_b``; 0 for NOM/IPP), hidden,
    num_actions; ``predict_other`` adds the IPP action-prediction head.
    """

    def __init__(
        self,
        obs_dim: int,
        goal_dim: int,
        other_dim: int,
        num_actions: int,
        hidden: int,
        predict_other: bool = False,
    ) -> None:
        super().__init__()
        self.obs_dim, self.goal_dim, self.other_dim = obs_dim, goal_dim, other_dim
        self.hidden = hidden
        self.w_in = _init(nn.Linear(obs_dim + goal_dim + other_dim, 4 * hidden))
        self.w_hh = _init(nn.Linear(hidden, 4 * hidden))
        self.fc1 = _init(nn.Linear(hidden, hidden))
        self.fc2 = _init(nn.Linear(hidden, hidden))
        self.policy = _init(nn.Linear(hidden, num_actions))
        self.value = _init(nn.Linear(hidden, 1))
        self.predict = _init(nn.Linear(hidden, num_actions)) if predict_other else None

    # -- pieces ------------------------------------------------------------------
    def input_gates(
        self, obs: torch.Tensor, z_a: torch.Tensor, z_b: torch.Tensor | None
    ) -> torch.Tensor:
        parts = [obs, z_a] if z_b is None or self.other_dim == 0 else [obs, z_a, z_b]
        return self.w_in(torch.cat(parts, dim=-1))

    def cell(self, input_gates: torch.Tensor, state: LSTMState) -> LSTMState:
        """One LSTM step from precomputed input gates ``[N, 4H]``."""
        return lstm_update(input_gates + self.w_hh(state.h), state.c)

    def trunk(self, h: torch.Tensor) -> torch.Tensor:
        return F.elu(self.fc2(F.elu(self.fc1(h))))

    def heads(self, h: torch.Tensor) -> NetOutput:
        x = self.trunk(h)
        pred = self.predict(x) if self.predict is not None else None
        return NetOutput(self.policy(x), self.value(x).squeeze(-1), pred)

    def initial_state(self, n: int, device: torch.device | str = "cpu") -> LSTMState:
        zeros = torch.zeros(n, self.hidden, device=device, dtype=self.w_hh.weight.dtype)
        return LSTMState(zeros, zeros.clone())

    # -- whole steps -------------------------------------------------------------
    def step(
        self, obs: torch.Tensor, z_a: torch.Tensor, z_b: torch.Tensor | None, state: LSTMState
    ) -> tuple[NetOutput, LSTMState]:
        """One step for ``N`` rows: inputs ``[N, ...]``; returns outputs and the new state."""
        new = self.cell(self.input_gates(obs, z_a, z_b), state)
        return self.heads(new.h), new

    def unroll(
        self, obs: torch.Tensor, z_a: torch.Tensor, z_b: torch.Tensor | None
    ) -> tuple[NetOutput, torch.Tensor]:
        """Unrolls from a zero state over ``[T, N, ...]`` inputs.

        Returns outputs ``[T, N, ...]`` and the hidden states ``[T, N, H]``. The input
        projection is computed for all steps at once; only the recurrence is a loop.
        """
        T, N = obs.shape[:2]
        gates_in = self.input_gates(obs, z_a, z_b)
        state = self.initial_state(N, obs.device)
        hs = []
        for gates_t in gates_in.unbind(0):
            state = self.cell(gates_t, state)
            hs.append(state.h)
        h = torch.stack(hs)
        return self.heads(h), h
