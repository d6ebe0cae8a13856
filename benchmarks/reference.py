"""The reference backend timed as one A3C worker: SOM on Coin, one episode at a time.

:func:`measure_reference` times :class:`somlab.reference.ReferenceBackend` itself, through
the trainer's own batch (:class:`~benchmarks.throughput.TrainerBench` with
``train.backend=reference``) at batch size 1 with one A2C update per episode (``train.algorithm
=a2c``), the default config otherwise (inference: the game's iterations, SGD lr 0.1,
temperature 1; loss: GAE advantages, policy gradient + 0.5 value − 0.01 entropy, reward
scale, advantage normalisation, gradient clipping, Adam). Each step the acting agent runs
its network on one row and the observer runs Algorithm 1's iterations through its whole
network with autograd; after the episode each agent takes its own update.

:func:`check_inference` verifies that the reference's inference gives the estimate of the
pooled fast path (:func:`somlab.models.pool.infer_and_advance`) from the same random numbers.
"""

from __future__ import annotations

import statistics
from dataclasses import dataclass

import torch
import torch.nn.functional as F

from benchmarks.throughput import Measurement, TrainerBench, measure
from somlab.config import RunConfig
from somlab.factories import build_agents, build_game, make_generator
from somlab.models.inference import infer_other_goal
from somlab.models.network import LSTMState
from somlab.models.pool import group_rows, infer_and_advance, stack_agents

OVERRIDES = [
    "train.backend=reference",
    "train.batch_size=1",
    "train.algorithm=a2c",
    "train.ppo_minibatches=1",
]
"""The reference as one A3C worker: one episode per batch, one gradient step per episode."""


@dataclass
class ReferenceResult:
    """Repeats of ``episodes`` episodes of the reference backend (batches of 1)."""

    measurement: Measurement

    @property
    def busy(self) -> list[float]:  # other processes' CPU share per repeat
        return self.measurement.busy

    def steps_per_s(self) -> list[float]:
        return self.measurement.steps_per_s()

    def median_steps_per_s(self) -> float:
        return statistics.median(self.steps_per_s())

    def shares(self) -> dict[str, float]:
        """Median share of the time per part over repeats: playing (acting and inference)
        and the update."""
        play = statistics.median(self.measurement.act_share())
        return {"play": play, "update": 1.0 - play}


def measure_reference(
    warmup: int, repeats: int, episodes: int, retries: int = 1
) -> ReferenceResult:
    bench = TrainerBench("coin", "som", OVERRIDES)
    return ReferenceResult(measure(bench, warmup, repeats, episodes, retries))


def check_inference(seed: int = 0, rows: int = 8) -> float:
    """Max |Δz̃| between the reference's inference and the pooled fast path, same noise."""
    config = RunConfig(game="coin", model="som", seed=seed)
    torch.manual_seed(seed)
    gen = make_generator(config)
    game = build_game(config, gen, batch_size=rows)
    agent = build_agents(config, game, ["som"])[0]
    game.reset()
    K, H = game.num_goals, agent.net.hidden
    obs = game.observe(game.acting_agent())
    z_self = F.one_hot(game.goals[:, 1], K).float()
    z0 = torch.randn(rows, K, generator=gen)
    saved = LSTMState(torch.randn(rows, H, generator=gen), torch.randn(rows, H, generator=gen))
    actions = torch.randint(game.num_actions, (rows,), generator=gen)
    steps, inf = config.num_inference_steps, config.inference
    state = gen.get_state()
    noise = torch.rand((steps, rows, K), generator=gen)
    plain = infer_other_goal(
        agent.net, obs, z_self, z0, saved, actions, noise, inf.lr, inf.temperature
    )
    gen.set_state(state)  # the pool draws the same [steps, rows, K] uniforms
    pooled, _ = infer_and_advance(
        stack_agents([agent]).net,
        group_rows(torch.zeros(rows, dtype=torch.long), 1),
        obs,
        z_self,
        z0,
        saved,
        actions,
        steps,
        inf.lr,
        inf.temperature,
        gen,
    )
    return float((plain - pooled).abs().max())
