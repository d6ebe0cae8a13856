"""Adam over a pool's stacked parameters (:class:`StackedAdam`), the pooled backend's
optimiser: one ``torch.optim.Adam`` per agent, as the reference backend has, in one fused
step."""

from __future__ import annotations

from collections import defaultdict
from typing import Any

import torch
from torch.optim.adam import adam

from somlab.config import RunConfig
from somlab.models.agents import Agent
from somlab.models.pool import unstack

ADAM_FLAGS = {
    "amsgrad": False,
    "maximize": False,
    "foreach": None,
    "capturable": False,
    "differentiable": False,
    "fused": None,
    "decoupled_weight_decay": False,
}
"""The entries of a ``torch.optim.Adam`` parameter group (torch 2.13) besides the
hyperparameters, as :func:`~somlab.backend.make_optimizer` leaves them: what
:meth:`StackedAdam.agent_state_dict` writes."""


class StackedAdam:
    """Adam (L2 weight decay, as ``torch.optim.Adam``) over a pool's stacked parameters
    ``{name: [P, ...]}``, with a step count per agent.

    Adam is elementwise, so one Adam over the stack is P Adams; :meth:`step` takes ``active``
    so that an agent without a minibatch keeps its parameters, moments and step count, as if
    its own optimiser had not been called. The arithmetic is torch's fused Adam kernel
    (``torch.optim.adam.adam(fused=True)``: one pass over the parameters instead of seven,
    the same update up to float rounding). :meth:`agent_state_dict` /
    :meth:`load_agent_state_dict` convert to and from one agent's ``torch.optim.Adam`` state
    (the checkpoint format, :func:`~somlab.backend.make_optimizer`'s).
    """

    def __init__(self, size: int, config: RunConfig) -> None:
        tc = config.train
        self.size = size
        self.lr, self.betas, self.eps = tc.lr, (tc.adam_beta1, tc.adam_beta2), tc.adam_eps
        self.weight_decay = tc.weight_decay
        self.config = config
        self.steps = [0] * size
        self.exp_avg: dict[str, torch.Tensor] = {}
        self.exp_avg_sq: dict[str, torch.Tensor] = {}

    @torch.no_grad()
    def step(self, params: dict[str, torch.Tensor], active: tuple[bool, ...]) -> None:
        """One Adam step of the ``active`` agents, from the gradients in ``params``."""
        by_count: dict[int, list[int]] = defaultdict(list)  # agents by their step count
        for i, a in enumerate(active):
            if a:
                self.steps[i] += 1
                by_count[self.steps[i]].append(i)
        lists: tuple[list[torch.Tensor], ...] = ([], [], [], [], [])
        for name, p in params.items():
            if p.grad is None:  # not on the loss's path (SPP's unused opponent value head)
                continue
            if name not in self.exp_avg:
                self.exp_avg[name] = torch.zeros_like(p)
                self.exp_avg_sq[name] = torch.zeros_like(p)
            m, v = self.exp_avg[name], self.exp_avg_sq[name]
            for count, members in by_count.items():
                # the whole stack when every agent is at this count (the usual case), else
                # each agent's own slice; the kernel adds 1 to the step it is given
                rows = [slice(None)] if len(members) == self.size else members
                for r in rows:
                    step = torch.tensor(float(count - 1), dtype=torch.float32, device=p.device)
                    for out, x in zip(lists, (p[r], p.grad[r], m[r], v[r], step), strict=True):
                        out.append(x)
        if not lists[0]:
            return
        adam(
            *lists[:4],
            [],
            lists[4],
            fused=True,
            amsgrad=False,
            beta1=self.betas[0],
            beta2=self.betas[1],
            lr=self.lr,
            weight_decay=self.weight_decay,
            eps=self.eps,
            maximize=False,
        )

    def agent_state_dict(self, index: int, agent: Agent) -> dict[str, Any]:
        """Agent ``index``'s part as the state dict of a ``torch.optim.Adam`` over
        ``agent.parameters()`` (what :func:`~somlab.backend.make_optimizer` builds), written as that
        optimiser's ``state_dict()`` writes it (tests/models/test_pool.py compares the two)
        without building one: a torch optimiser imports ``torch._dynamo`` when it is made
        (~2 s of CPU, as much as importing torch), which the pooled backend needs nowhere
        else. Its hyperparameters are the ones this optimiser holds: the config's, or those of
        the state last loaded (a resumed run keeps its config, so the same)."""
        state: dict[int, dict[str, torch.Tensor]] = {}
        names = [name for name, _ in agent.named_parameters()]
        if self.steps[index]:
            for i, name in enumerate(names):
                if name in self.exp_avg:
                    state[i] = {
                        "step": torch.tensor(float(self.steps[index])),
                        "exp_avg": unstack(self.exp_avg[name], index),
                        "exp_avg_sq": unstack(self.exp_avg_sq[name], index),
                    }
        group = {
            "lr": self.lr,
            "betas": self.betas,
            "eps": self.eps,
            "weight_decay": self.weight_decay,
            **ADAM_FLAGS,
            "params": list(range(len(names))),
        }
        return {"state": state, "param_groups": [group]}

    def load_agent_state_dict(self, index: int, agent: Agent, state: dict[str, Any]) -> None:
        """Loads a ``torch.optim.Adam`` state dict of ``agent`` into position ``index``, its
        hyperparameters included (as ``Optimizer.load_state_dict`` would, without building
        one: :meth:`agent_state_dict`)."""
        groups = state["param_groups"]
        named = list(agent.named_parameters())
        if len(groups) != 1 or len(groups[0]["params"]) != len(named):
            raise ValueError(
                f"an Adam state dict of {[len(g['params']) for g in groups]} parameters in "
                f"{len(groups)} groups does not fit an agent of {len(named)} parameters"
            )
        group = groups[0]
        self.lr, self.betas, self.eps = group["lr"], tuple(group["betas"]), group["eps"]
        self.weight_decay = group["weight_decay"]
        steps = set()
        for position, (name, p) in zip(group["params"], named, strict=True):
            st = state["state"].get(position)
            if not st:
                continue
            steps.add(int(st["step"]))
            if name not in self.exp_avg:
                shape = (self.size, *(p.shape[::-1] if p.dim() == 2 else p.shape))
                self.exp_avg[name] = p.new_zeros(shape)
                self.exp_avg_sq[name] = p.new_zeros(shape)
            for stacked, x in ((self.exp_avg, st["exp_avg"]), (self.exp_avg_sq, st["exp_avg_sq"])):
                x = x.to(device=p.device, dtype=p.dtype)
                stacked[name][index] = x.t() if x.dim() == 2 else x
        if len(steps) > 1:
            raise ValueError(f"an agent's Adam state has several step counts: {sorted(steps)}")
        self.steps[index] = steps.pop() if steps else 0
