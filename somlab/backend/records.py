"""What both backends play with and record: the inference settings, a played batch
(:class:`Rollout`, and :class:`StepRecord` for a recorder), a learner's own-turn
:class:`Sequences`, and the parts of a step that both play alike. Neither backend is
imported here; both import this (:mod:`somlab.reference`, :mod:`somlab.rollout` and
:mod:`somlab.learner`).

Turn structure: at game step ``t`` the acting slot ``a`` acts with ``f_self`` from its own
view; the observing slot ``o = 1 - a`` then (SOM) runs goal inference on ``a``'s action
from ``a``'s view, and advances its ``f_other`` state (exact inference: one state per
candidate goal, and the posterior over the goals; :mod:`somlab.models.inference`).
``f_self`` advances only on a slot's own turns, so each slot's own-turn sequence is what
its learner trains on.

Shapes: per-step buffers are ``[T, B, ...]`` (T = game.max_steps, the acting row of each
episode); :func:`slot_sequences` regroups them per slot into ``[K, B, ...]`` own-turn
sequences (K = ceil(T / 2)), turn ``k`` of slot ``s`` being step ``2k + (first_mover != s)``.

A slot may be played by a scripted player instead of an agent (Recipe's ``--opponent
doubled-first``): its agent id is :data:`~somlab.factories.SCRIPTED_ID`, and it moves by
:func:`scripted_move`. A SOM agent facing it infers its goal as it infers an agent's.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from typing import NamedTuple

import torch
import torch.nn.functional as F

from somlab.config import POLICY_ESTIMATES, InferenceConfig, RunConfig
from somlab.factories import SCRIPTED_ID
from somlab.games.base import TurnBasedGame
from somlab.games.scripted import Player
from somlab.models.sparse import Observations, SparseRows

# ----------------------------------------------------------------------------- settings


@dataclass(frozen=True)
class InferenceSettings:
    """SOM's inference as a batch plays it: a run's :class:`~somlab.config.InferenceConfig`
    resolved (``num_steps`` the game's when the config says 0), whether each SGD iteration
    runs as a compiled kernel (``train.compile``; :mod:`somlab.models.kernels`), and what
    SOM's policy is fed as the other's goal (``policy_estimate``, one of
    :data:`~somlab.config.POLICY_ESTIMATES`): "inferred" (the paper's) unless an evaluation
    ablates it (``somlab eval --estimate``); inference runs the same either way.

    It has no defaults of its own: build it from a config (:meth:`from_config`, or
    :meth:`of` for a game and a few of InferenceConfig's fields), so that every default is
    InferenceConfig's (tests/test_defaults.py)."""

    method: str  # "sgd" (the paper's iterations) or "exact" (the posterior over the goals)
    num_steps: int  # SGD iterations per observed action
    lr: float  # SGD's learning rate on the estimate
    temperature: float  # the Gumbel-softmax temperature
    compiled: bool
    policy_estimate: str

    def __post_init__(self) -> None:
        if self.policy_estimate not in POLICY_ESTIMATES:
            raise ValueError(
                f"policy_estimate must be one of {', '.join(POLICY_ESTIMATES)}, "
                f"got {self.policy_estimate!r}"
            )

    @property
    def exact(self) -> bool:
        return self.method == "exact"

    @classmethod
    def from_config(
        cls, config: RunConfig, episodes: int | None = None, policy_estimate: str = "inferred"
    ) -> InferenceSettings:
        """The settings of ``config`` for a job of ``episodes`` (default: the whole run)."""
        inf = config.inference
        return cls(
            method=inf.method,
            num_steps=config.num_inference_steps,
            lr=inf.lr,
            temperature=inf.temperature,
            compiled=config.compiles(episodes),
            policy_estimate=policy_estimate,
        )

    @classmethod
    def of(
        cls, game: str = "coin", compiled: bool = False, policy_estimate: str = "inferred", **inf
    ) -> InferenceSettings:
        """The settings of a run of ``game`` whose ``inference`` section sets ``inf``
        (InferenceConfig's fields; the rest at its defaults), uncompiled unless told: for
        playing a batch without a run's config (tests, experiments)."""
        config = RunConfig(game=game, inference=InferenceConfig(**inf))
        return dataclasses.replace(
            cls.from_config(config), compiled=compiled, policy_estimate=policy_estimate
        )


# ----------------------------------------------------------------------------- records


class StepRecord(NamedTuple):
    """What one step of a backend's ``play_batch`` knew, for an optional recorder (the
    episode replays of :mod:`somlab.replay`); all shapes ``[B, ...]``, read after the move."""

    t: int
    game: TurnBasedGame  # the state after the move of step t
    acting: torch.Tensor  # [B] the slot that moved
    actions: torch.Tensor  # [B] its action
    live: torch.Tensor  # [B] bool: the episode was running at this step
    policy: torch.Tensor  # [B, A] the mover's action distribution; NaN where a script moved
    predicted: torch.Tensor  # [B, A] IPP/SPP: the mover's predicted distribution of the
    # other's next action; NaN in rows of other kinds
    estimate_logits: torch.Tensor  # [B, 2, K] each slot's z̃_other after this step's inference
    # (exact inference: the log-posterior; softmax of either is the belief shown)


class Sequences(NamedTuple):
    """One learner's own-turn data; all shapes ``[K, N, ...]`` (N sequences)."""

    obs: Observations  # [K, N, D], dense or its non-zeros (train.sparse_observations)
    z_self: torch.Tensor  # [K, N, G]
    z_other: torch.Tensor | None  # [K, N, G] one-hot fed to f_self (SOM, TOG) or None
    actions: torch.Tensor  # [K, N] long
    logp: torch.Tensor  # [K, N] log-prob under the acting policy
    values: torch.Tensor  # [K, N]
    rewards: torch.Tensor  # [K, N] reward earned from this turn up to the next
    valid: torch.Tensor  # [K, N] bool: the turn was played (episode still running)
    pred_target: torch.Tensor  # [K, N] long: the other's next action, -1 if none


@dataclass
class Rollout:
    """Everything recorded while playing one batch."""

    first_mover: torch.Tensor  # [B]
    acting: torch.Tensor  # [T, B]
    obs: torch.Tensor | None  # [T, B, D] acting slot's view; None: in ``obs_rows`` only
    actions: torch.Tensor  # [T, B]
    logp: torch.Tensor  # [T, B]
    values: torch.Tensor  # [T, B]
    rewards: torch.Tensor  # [T, B, 2]
    step_valid: torch.Tensor  # [T, B]
    goals: torch.Tensor  # [B, 2]
    agent_ids: torch.Tensor  # [B, 2] learner index of each slot (SCRIPTED_ID: a script)
    z_other_in: dict[int, torch.Tensor] = field(default_factory=dict)  # slot -> [T, B, G]
    obs_rows: SparseRows | None = None  # [T, B, D] ``obs`` as its non-zeros (sparse_obs)
    estimate: torch.Tensor | None = None  # [T, B] argmax estimate of the observer after step t
    pred_correct: torch.Tensor | None = None  # [T, B] float: predicted other's next action
    stats: dict[str, torch.Tensor] = field(default_factory=dict)

    def dense_obs(self) -> torch.Tensor:
        """``obs``, from ``obs_rows`` when the batch recorded only those (sparse_obs)."""
        return self.obs if self.obs is not None else self.obs_rows.to_dense()


# ----------------------------------------------------------------------------- a step


def initial_estimate(
    batch: int, num_goals: int, inference: InferenceSettings, device: torch.device | str
) -> torch.Tensor:
    """Each slot's estimate before any move of the other ``[B, 2, K]``: the paper's ``1/K``
    in every entry (SGD's logits), or the log of the uniform prior (exact). Both are flat:
    softmax gives 1/K and argmax the first goal."""
    value = -math.log(num_goals) if inference.exact else 1.0 / num_goals
    return torch.full((batch, 2, num_goals), value, device=device)


def wrong_goals(game_name: str, goals: torch.Tensor, num_goals: int) -> torch.Tensor:
    """``[B, 2]``: for each slot, a goal the other could have been dealt and was not (the
    ``"wrong"`` input of :func:`som_goal_input`). Coin: the colour neither holds; Recipe: the
    other recipe that shares one type with the slot's own (``own + 1`` when the two hold the
    same recipe); Door: the other's goal + 1 (mod 5). ``goals`` ``[B, 2]``."""
    own, other = goals, goals.flip(1)
    if game_name == "coin":
        return 3 - own - other
    if game_name == "recipe":
        mirror = (2 * own - other) % num_goals
        return torch.where(mirror == other, (own + 1) % num_goals, mirror)
    return (other + 1) % num_goals


def som_goal_input(
    mode: str,
    estimate: torch.Tensor,
    true_goal: torch.Tensor,
    wrong_goal: torch.Tensor,
    before_evidence: bool,
) -> torch.Tensor:
    """What SOM's ``f_self`` is fed as the other's goal, ``[N, K]``, from its estimate
    ``[N, K]`` (SGD's logits or the log posterior) and the one-hots of the other's true and a
    wrong goal ``[N, K]``. ``mode`` (:data:`~somlab.config.POLICY_ESTIMATES`):

    - "inferred": the one-hot of the estimate's argmax (Algorithm 1, the paper's). Before any
      move of the other the estimate is flat and its argmax is goal 0, so the first mover's
      first turn is fed goal 0 whatever the other's goal;
    - "true": the other's true goal (what TOG is fed); "wrong": a wrong one (:func:`wrong_goals`);
    - "uniform": ``1/K`` in every entry; "zero": all zeros;
    - "uniform-start": as "inferred", but ``1/K`` before any evidence (``before_evidence``:
      the step is the episode's first, where the first mover has seen no move).
    """
    K = estimate.shape[-1]
    if mode == "inferred" or (mode == "uniform-start" and not before_evidence):
        return F.one_hot(estimate.argmax(-1), K).float()
    if mode == "true":
        return true_goal
    if mode == "wrong":
        return wrong_goal
    if mode in ("uniform", "uniform-start"):
        return torch.full_like(true_goal, 1.0 / K)
    if mode == "zero":
        return torch.zeros_like(true_goal)
    raise ValueError(f"unknown policy estimate {mode!r}; choose one of {POLICY_ESTIMATES}")


def scripted_rows(agent_ids: torch.Tensor, scripted: Player | None) -> torch.Tensor | None:
    """``[B, 2]`` bool: the slots a scripted player plays (agent id
    :data:`~somlab.factories.SCRIPTED_ID`), or None where there are none. ValueError when
    there are and no ``scripted`` player is given."""
    by_script = agent_ids == SCRIPTED_ID
    if not bool(by_script.any()):
        return None
    if scripted is None:
        raise ValueError(
            f"agent_ids holds scripted slots ({SCRIPTED_ID}) but no scripted player was given"
        )
    return by_script


def scripted_move(
    game: TurnBasedGame,
    by_script: torch.Tensor,
    scripted: Player,
    actions: torch.Tensor,
    generator: torch.Generator,
) -> tuple[torch.Tensor, torch.Tensor]:
    """The actions ``[B]`` with the scripted player's move where it is the mover (its
    ``[B, 2]`` slots ``by_script``), and those rows ``[B]``. The player draws its tie-breaks
    from ``generator`` after the agents' actions are drawn (both backends alike)."""
    mover = by_script[game._arange, game.acting_agent()]
    return torch.where(mover, scripted(game, generator), actions), mover


def step_record(
    t: int,
    game: TurnBasedGame,
    acting: torch.Tensor,
    actions: torch.Tensor,
    live: torch.Tensor,
    logits: torch.Tensor,
    pred_logits: torch.Tensor,
    estimate: torch.Tensor,
    scripted_mover: torch.Tensor | None,
) -> StepRecord:
    """Step ``t``'s :class:`StepRecord` from the movers' policy logits ``[B, A]``, the
    predictions' logits ``[B, A]`` (NaN where none) and the estimates ``[B, 2, K]`` (copied);
    ``scripted_mover`` ``[B]``: the rows where a script moved (no policy), or None."""
    policy = F.softmax(logits, -1)
    if scripted_mover is not None:
        policy[scripted_mover] = float("nan")
    predicted = F.softmax(pred_logits, -1)
    return StepRecord(t, game, acting, actions, live, policy, predicted, estimate.clone())


def prediction_accuracy(ro: Rollout, pred_next: torch.Tensor) -> torch.Tensor:
    """``[T, B]``: 1 where the prediction made at step t (IPP, SPP; ``pred_next`` ``[T, B]``,
    -1 where none) is the other's action at step t+1, 0 where it is not, NaN where either
    is missing (no prediction, or the episode over)."""
    valid_next = torch.zeros_like(ro.step_valid)
    valid_next[:-1] = ro.step_valid[1:]
    target = torch.full_like(pred_next, -1)
    target[:-1] = ro.actions[1:]
    target = torch.where(valid_next, target, torch.full_like(target, -1))
    nan = torch.full_like(ro.logp, float("nan"))
    correct = torch.where(target >= 0, (pred_next == target).float(), nan)
    return torch.where(pred_next >= 0, correct, nan)


# ----------------------------------------------------------------------------- sequences


def slot_sequences(ro: Rollout, slot: int, num_goals: int, sparse: bool = False) -> Sequences:
    """Slot ``slot``'s own turns as ``[K, B, ...]`` sequences (see module docstring); with
    ``sparse`` (and ``ro.obs_rows`` recorded) ``obs`` is :class:`SparseRows`."""
    T, B = ro.actions.shape
    K = (T + 1) // 2
    offset = (ro.first_mover != slot).long()  # [B] 0 if this slot moves first
    k = torch.arange(K, device=ro.actions.device)[:, None]
    steps = 2 * k + offset[None, :]  # [K, B]
    in_range = steps < T
    steps_c = steps.clamp(max=T - 1)
    cols = torch.arange(B, device=ro.actions.device)[None, :].expand(K, -1)

    def pick(x: torch.Tensor) -> torch.Tensor:
        return x[steps_c, cols]

    valid = in_range & pick(ro.step_valid)
    # Reward earned from this turn up to (not including) the slot's next turn; the
    # second mover's first turn also collects step 0's reward.
    r = ro.rewards[:, :, slot]  # [T, B]
    r_next = torch.zeros_like(r)
    r_next[:-1] = r[1:]
    rewards = torch.where(in_range, pick(r) + pick(r_next), torch.zeros_like(pick(r)))
    rewards[0] += torch.where(offset == 1, r[0], torch.zeros_like(r[0]))
    target = torch.full_like(ro.actions, -1)
    target[:-1] = torch.where(
        ro.step_valid[1:], ro.actions[1:], torch.full_like(ro.actions[1:], -1)
    )
    pred_target = torch.where(valid, pick(target), torch.full_like(pick(target), -1))
    z_self = F.one_hot(ro.goals[:, slot], num_goals).float()[None].expand(K, -1, -1)
    z_other = ro.z_other_in.get(slot)
    return Sequences(
        obs=pick(ro.obs_rows if sparse and ro.obs_rows is not None else ro.dense_obs()),
        z_self=z_self,
        z_other=pick(z_other) if z_other is not None else None,
        actions=pick(ro.actions),
        logp=pick(ro.logp),
        values=pick(ro.values),
        rewards=rewards,
        valid=valid,
        pred_target=pred_target,
    )


def _index(seq: Sequences, cols: torch.Tensor) -> Sequences:
    return Sequences(*[x[:, cols] if x is not None else None for x in seq])


def learner_sequences(ro: Rollout, learner: int, num_goals: int) -> Sequences | None:
    """The own-turn sequences of the episodes ``learner`` (an index into ``ro.agent_ids``)
    played, over both slots: slot 0's episodes first, then slot 1's; None if it played
    none."""
    parts = []
    for slot in (0, 1):
        cols = (ro.agent_ids[:, slot] == learner).nonzero().squeeze(1)
        if cols.numel():
            parts.append(_index(slot_sequences(ro, slot, num_goals), cols))
    if not parts:
        return None
    if len(parts) == 1:
        return parts[0]
    return Sequences(
        *[torch.cat(xs, dim=1) if xs[0] is not None else None for xs in zip(*parts, strict=True)]
    )
