"""How much memory a run needs, estimated from its config before anything is allocated, and
the check that refuses a config this machine cannot hold (#32: ``--set
net.hidden_size=1000000`` grew to 21 GB and was killed by the kernel with no message).

The estimate is the peak growth of a training process's resident memory, in four parts:

- **networks**: every agent's parameters (Door: the whole pool; SPP: two networks) times
  :data:`BYTES_PER_PARAMETER`: the float32 weights, their gradients, Adam's two moments,
  the pooled backend's stacked weights and their gradients, and the checkpoint serialised
  in memory before it is written;
- **rollout**: the buffers of one batch, ``game.max_steps x batch`` rows of the acting
  agent's view, LSTM states, gates and what the update keeps for its backward pass
  (:data:`ROW_BYTES_PER_HIDDEN` per hidden unit), and with
  ``train.sparse_observations = false`` the dense observations (``obs_dim`` floats per row
  and view);
- **SOM inference**: per episode, one ``f_other`` state and its gates per candidate goal;
- **fixed**: torch's first use of its kernels and thread pools, and ``torch.compile``'s
  compiler when the run compiles.

The constants were measured (peak RSS growth, ``resource.getrusage``, over two batches
and a checkpoint) on this machine's CPU build of torch; ``tests/test_memory.py`` checks the
estimate is within a factor of 2 of the measurement on small configs of each game.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from somlab.config import ConfigError, RunConfig

BYTES_PER_PARAMETER = 48
"""Twelve float32 copies of each parameter: weights, gradient, Adam's two moments, the
pooled backend's stacked weights and gradients, the checkpoint's bytes in memory (twice,
as serialised and as written), and the optimiser's temporaries."""
ROW_BYTES = 800
"""Per row of a batch (a step of an episode), whatever the width: sparse observations'
indices, actions, log-probabilities, values, rewards, masks."""
ROW_BYTES_PER_HIDDEN = 24
"""Per row and hidden unit: LSTM states, gates and activations kept for the update."""
DENSE_OBS_COPIES = 4
"""Dense observations (``train.sparse_observations = false``): float32 copies per row."""
SOM_STATE_FLOATS = 8
"""SOM inference, per episode, candidate goal and hidden unit: ``f_other``'s h, c, gates."""
FIXED_BYTES = 100 * 2**20
"""Torch's first use of its kernels, allocator and thread pools, and the first checkpoint's
serialiser (measured 80 to 100 MB)."""
COMPILE_BYTES = 250 * 2**20
"""``torch.compile``'s compiler and kernels, once per process (measured ~200 MB)."""


@dataclass(frozen=True)
class MemoryEstimate:
    """The estimated peak memory growth of a run, in bytes, by part."""

    networks: int
    rollout: int
    inference: int
    fixed: int

    @property
    def total(self) -> int:
        return self.networks + self.rollout + self.inference + self.fixed

    def largest(self) -> str:
        parts = {"networks": self.networks, "rollout": self.rollout, "inference": self.inference}
        return max(parts, key=parts.__getitem__)


def policy_parameters(
    obs_dim: int, goal_dim: int, other_dim: int, num_actions: int, hidden: int, predicts: bool
) -> int:
    """The parameters of one :class:`~somlab.models.network.PolicyNetwork`: the LSTM's input
    and recurrent projections, two hidden layers, the policy and value heads (and IPP's
    prediction head)."""
    lstm = (obs_dim + goal_dim + other_dim) * 4 * hidden + 4 * hidden
    lstm += hidden * 4 * hidden + 4 * hidden
    trunk = 2 * (hidden * hidden + hidden)
    heads = (hidden + 1) * num_actions + hidden + 1
    heads += (hidden + 1) * num_actions if predicts else 0
    return lstm + trunk + heads


def agent_parameters(kind: str, obs_dim: int, num_goals: int, num_actions: int, hidden: int) -> int:
    """The parameters of one :class:`~somlab.models.agents.Agent` of ``kind``."""
    other = {"som": num_goals, "tog": num_goals, "nom": 0, "ipp": 0, "spp": hidden}[kind]
    n = policy_parameters(obs_dim, num_goals, other, num_actions, hidden, kind == "ipp")
    if kind == "spp":  # the separate opponent network
        n += policy_parameters(obs_dim, num_goals, 0, num_actions, hidden, False)
    return n


def estimate(config: RunConfig) -> MemoryEstimate:
    """The estimated peak memory growth of training ``config`` (nothing is allocated but a
    game of one episode, for its sizes). A scripted player has no network: its batch only."""
    from somlab.factories import build_game, make_generator

    game = build_game(config, make_generator(config), batch_size=1)
    hidden, batch = config.hidden_size, config.batch_size
    if config.is_scripted:
        rows = game.max_steps * min(batch, config.episodes)
        return MemoryEstimate(0, rows * ROW_BYTES, 0, FIXED_BYTES)
    kinds = _learners(config)
    params = sum(
        count * agent_parameters(kind, game.obs_dim, game.num_goals, game.num_actions, hidden)
        for kind, count in kinds.items()
    )
    row = ROW_BYTES + ROW_BYTES_PER_HIDDEN * hidden
    if not config.train.sparse_observations:
        row += DENSE_OBS_COPIES * 4 * game.obs_dim
    soms = "som" in kinds
    inference = batch * game.num_goals * hidden * SOM_STATE_FLOATS * 4 if soms else 0
    fixed = FIXED_BYTES + (COMPILE_BYTES if config.compiles() else 0)
    return MemoryEstimate(
        params * BYTES_PER_PARAMETER, game.max_steps * batch * row, inference, fixed
    )


def available_bytes(device: str = "cpu") -> int:
    """The memory this process may still take: the machine's available memory (psutil),
    or less where a cgroup (a container's limit) allows less; a CUDA device's free memory."""
    if device.startswith("cuda"):
        import torch

        return torch.cuda.mem_get_info(torch.device(device))[0]
    import psutil

    free = psutil.virtual_memory().available
    limit, used = Path("/sys/fs/cgroup/memory.max"), Path("/sys/fs/cgroup/memory.current")
    try:
        text = limit.read_text().strip()
        if text != "max":
            free = min(free, int(text) - int(used.read_text()))
    except (OSError, ValueError):
        pass
    return free


def _size(n: int) -> str:
    if n >= 10 * 2**30:
        return f"{n / 2**30:,.0f} GB"
    return f"{n / 2**30:.1f} GB" if n >= 2**30 else f"{n / 2**20:.0f} MB"


def check_fits(config: RunConfig, available: int | None = None) -> MemoryEstimate:
    """Raises :class:`~somlab.config.ConfigError` (one line, with the estimate) when
    ``config``'s estimated memory exceeds what this machine has available (``available``
    bytes, default :func:`available_bytes`); returns the estimate otherwise."""
    need = estimate(config)
    free = available_bytes(config.train.device) if available is None else available
    if need.total > free:
        where = "this machine" if not config.train.device.startswith("cuda") else "the GPU"
        largest = need.largest()
        hint = {
            "networks": "net.hidden_size"
            + (" or game_options.door_pool_size" if config.game == "door" else ""),
            "rollout": "train.batch_size or net.hidden_size",
            "inference": "train.batch_size or net.hidden_size",
        }[largest]
        raise ConfigError(
            f"{config.run_name} needs about {_size(need.total)} of memory ({largest}: "
            f"{_size(getattr(need, largest))}; hidden size {config.hidden_size:,}, batch "
            f"{config.batch_size:,}, {_agents(config)}) and {where} has {_size(free)} "
            f"available; lower {hint}"
        )
    return need


def _learners(config: RunConfig) -> dict[str, int]:
    """How many agents of each kind learn (:func:`somlab.factories.learner_kinds`, counted
    without listing a pool of any size)."""
    if config.game == "door":
        return {config.model: config.game_options.door_pool_size}
    from somlab.factories import learner_kinds

    kinds: dict[str, int] = {}
    for kind in learner_kinds(config):  # a scripted opponent is none
        kinds[kind] = kinds.get(kind, 0) + 1
    return kinds


def _agents(config: RunConfig) -> str:
    n = sum(_learners(config).values())
    return f"{n:,} agents" if n != 1 else "1 agent"
