"""Typed configuration: one dataclass per concern, the paper's per-game defaults, validated
up front with messages that say what to do. Flattened into MLflow params as ``section.field``.

Overrides use the same dotted names: ``--set train.lr=3e-4 --set inference.num_steps=5``.
"""

from __future__ import annotations

import dataclasses
import decimal
import json
import math
from dataclasses import asdict, dataclass, field, fields
from typing import Any

# The registry of names: games, the learned models, each game's scripted players (its
# yardsticks), the Recipe pairings and the inference-step sweep. Everything else imports them.
GAME_NAMES = ("coin", "recipe", "door")
LEARNED_MODELS = ("som", "tog", "nom", "ipp", "spp")
SCRIPTED_MODELS = {
    "coin": ("random", "greedy-own", "greedy-both", "greedy-all"),
    "recipe": ("random", "greedy-own"),
    "door": ("random", "greedy-own", "greedy-both"),
}
BOUND_MODELS = {
    "recipe": ("single-first", "doubled-first", "oracle"),
    "door": ("by-position",),
}
"""Scripted players that bound what knowing the other's goal is worth (issue #29; not the
paper's; :data:`somlab.games.scripted.BOUNDS`): scripted models like those of
``SCRIPTED_MODELS``, which are the paper's yardsticks, but kept apart from them."""
BOUND_PAIRS = {
    "recipe": (
        ("oracle", "greedy-own"),
        ("oracle", "single-first"),
        ("oracle", "doubled-first"),
        ("single-first", "greedy-own"),
        ("doubled-first", "greedy-own"),
        ("single-first", "doubled-first"),
        ("single-first", "single-first"),
        ("doubled-first", "doubled-first"),
    ),
    "door": (("by-position", "by-position"),),
}
"""The scripted runs of the bounds (slot 0, slot 1): on Recipe the oracle, told the other's
recipe, against each opponent that is not (greedy-own, single-first, doubled-first), and those
players against one another (greedy-own against itself is a yardstick), so that the best
player not told is known against each; on Door the by-position pair."""
RECIPE_PAIRS = (("som", "nom"), ("som", "ipp"), ("som", "spp"), ("som", "tog"), ("nom", "spp"))
"""The Recipe pairings of the paper's Figure 4 (slot 0 against slot 1), beside every model
against itself."""
NINF_STEPS = (1, 5, 10, 20)
"""SOM's inference-step counts of the paper's Figure 7 (the ``ninf`` sweep)."""
BACKEND_NAMES = ("pooled", "reference")
"""The backends ``train.backend`` may name (:mod:`somlab.backend`): the same numbers from the
same seed, played by stacked weights (pooled) or per agent as Algorithm 1 (reference)."""
POLICY_ESTIMATES = ("inferred", "true", "wrong", "uniform", "zero", "uniform-start")
"""What SOM's policy may be fed as the other's goal (:func:`somlab.backend.records.som_goal_input`):
only "inferred" is the paper's; the others are evaluation-time ablations (issue #29,
``somlab eval --estimate``)."""
HIDDEN_DEFAULT = {"coin": 64, "recipe": 64, "door": 128}  # paper §4 "Training Details"
NUM_STEPS_DEFAULT = {"coin": 10, "recipe": 5, "door": 10}
"""SOM's inference steps when ``inference.num_steps`` is 0: the paper's 10 (§4 "Training
Details"), and 5 on Recipe, whose figure caption says SOM used 5 updates there."""
BATCH_DEFAULT = {"coin": 1024, "recipe": 512, "door": 1024}
"""Episodes per batched update when ``train.batch_size`` is 0 (the paper, with A3C, has
none): per game, the batch that reached the learning targets soonest in wall-clock time
(docs/DECISIONS.md, "Training defaults" and "Recipe and Door learn")."""
DEFAULT_THREADS = 1
"""torch intra-op threads per training process unless told otherwise (``train.threads``,
``--threads``): one thread is within 0.91-1.06x of its idle speed beside a busy process on
every game, where two fall to 0.34-0.45x of one thread's (and gain only 1.2-1.7x when the
machine is idle): docs/PERFORMANCE.md, "Threads". More cores are used by more processes
(``--workers N``), not more threads."""
COMPILE_MIN_BATCHES = 50
"""``train.compile = "auto"`` compiles the kernels for a job of at least this many batches:
compiling costs seconds once per process and makes each SOM batch faster, so it pays only
after some tens of batches (docs/PERFORMANCE.md has the measurements); a shorter run stays
eager."""


class ConfigError(ValueError):
    """A configuration value a user must fix; the message says how."""


@dataclass
class GameConfig:
    """Game variant options (the rules themselves are fixed by SPEC §3)."""

    frame: str = "egocentric"
    """Observation frame: "egocentric" (re-centred on the observing agent; the default
    because Coin is learnt in fewer episodes with it, measured in docs/DECISIONS.md) or
    "absolute" (the paper's layout, SPEC §3)."""
    recipe_allow_same_recipe: bool = False
    """Recipe: may the adversarial partner get the very same recipe (paper is silent)."""
    door_pool_size: int = 5
    """Door: number of agents in the pool; each episode draws two distinct ones."""
    coin_reward_timing: str = "incremental"
    """Coin: "incremental" (each collection pays both agents the change it makes to R, so
    an episode's rewards sum to exactly the paper's R; the default because it learns ~1.5x
    faster per episode, docs/DECISIONS.md) or "end" (the paper: R paid once, at the end)."""

    recipe_reward_timing: str = "per_item"
    """Recipe: "end" (the paper: +1 for crafting and −0.1 per unneeded item, paid once at
    the end), "incremental" (the same amounts paid on the picks that earn them) or
    "per_item" (the +1 accrues by item, 1/3 per needed pick, paid back at the end by an
    agent that did not craft). Each sums to exactly the paper's reward per episode. The
    default because with "end" or "incremental" pre-training collapses to picking nothing
    and never crafts, and with "per_item" NOM crafts 96% after 123k episodes
    (docs/DECISIONS.md)."""

    def validate(self) -> None:
        if self.frame not in ("absolute", "egocentric"):
            raise ConfigError(
                f"game_options.frame must be 'absolute' or 'egocentric', got {self.frame!r}"
            )
        timings = {
            "coin_reward_timing": ("end", "incremental"),
            "recipe_reward_timing": ("end", "incremental", "per_item"),
        }
        for name, allowed in timings.items():
            if getattr(self, name) not in allowed:
                raise ConfigError(
                    f"game_options.{name} must be one of {', '.join(allowed)}, "
                    f"got {getattr(self, name)!r}"
                )
        if self.door_pool_size < 2:
            raise ConfigError(
                f"game_options.door_pool_size must be >= 2, got {self.door_pool_size}"
            )


@dataclass
class ModelConfig:
    """Network and model options."""

    hidden_size: int = 0
    """LSTM/FC width; 0 = the paper's per-game value (64 Coin/Recipe, 128 Door)."""
    action_pred_coef: float = 1.0
    """IPP/SPP: weight of the other's-action cross-entropy in the loss (paper silent)."""
    spp_detach_opponent: bool = True
    """SPP: the opponent network is trained only by its cross-entropy (no policy gradient
    flows into it through its hidden state), as a separate network."""

    def validate(self) -> None:
        if self.hidden_size < 0:
            raise ConfigError(
                f"net.hidden_size must be >= 0 (0 = paper default), got {self.hidden_size}"
            )
        if not (self.action_pred_coef >= 0 and math.isfinite(self.action_pred_coef)):
            raise ConfigError(
                f"net.action_pred_coef must be a finite number >= 0, got {self.action_pred_coef}"
            )


INFERENCE_METHODS = ("sgd", "exact")


@dataclass
class InferenceConfig:
    """SOM goal inference (paper §3, §4 "Training Details")."""

    method: str = "sgd"
    """How a SOM agent infers the other's goal: "sgd" (the paper's Algorithm 1: SGD on
    z̃_other through its own network) or "exact" (the posterior over the K goals under its
    own network, uniform prior: one f_other state per candidate goal, each advanced with
    that goal, and the log-likelihood of the other's actions summed for each;
    :func:`somlab.models.inference.goal_log_likelihoods`). Either way the policy is fed
    ``onehot(argmax)`` of the estimate. ``num_steps``, ``lr`` and ``temperature`` apply to
    "sgd" only."""
    num_steps: int = 0
    """SGD iterations on z̃_other after each observed action; 0 = the paper's per-game
    value, :data:`NUM_STEPS_DEFAULT` (10; Recipe 5)."""
    lr: float = 0.1
    """SGD learning rate on z̃_other (paper: 0.1)."""
    temperature: float = 1.0
    """Gumbel-softmax temperature (paper silent; 1.0)."""

    def validate(self) -> None:
        if self.method not in INFERENCE_METHODS:
            raise ConfigError(f"inference.method must be 'sgd' or 'exact', got {self.method!r}")
        if not 0 <= self.num_steps <= 1000:
            raise ConfigError(f"inference.num_steps must be in [0, 1000], got {self.num_steps}")
        if not (self.lr > 0 and math.isfinite(self.lr)):
            raise ConfigError(f"inference.lr must be a finite number > 0, got {self.lr}")
        if not self.temperature > 0:
            raise ConfigError(f"inference.temperature must be > 0, got {self.temperature}")


@dataclass
class TrainConfig:
    """The optimiser and the batched actor-critic update (SPEC §1).

    Paper: A3C, entropy 0.01, value 0.5, γ 0.99, Adam(0.9, 0.999, 1e-8, wd 0), lr 1e-4. The
    defaults differ only where measured learning efficiency required it on batched updates;
    docs/DECISIONS.md gives the measurements.
    """

    backend: str = "pooled"
    """How batches are played and learned from: "pooled" (the agents of one kind on stacked
    weights, the fast path) or "reference" (Algorithm 1 per agent, :mod:`somlab.reference`;
    the same numbers, slower). ``sparse_observations`` and ``compile`` apply to "pooled"."""
    algorithm: str = "ppo"
    """"ppo" (clipped objective, several epochs per batch) or "a2c" (one gradient step)."""
    batch_size: int = 0
    """Episodes played in parallel and used for one update; 0 = the game's default,
    :data:`BATCH_DEFAULT` (Coin and Door 1024, Recipe 512; each measured against other sizes
    by wall-clock time to skill, docs/DECISIONS.md)."""
    lr: float = 1e-3
    """Adam learning rate (paper: 1e-4 with one A3C update per episode)."""
    adam_beta1: float = 0.9
    adam_beta2: float = 0.999
    adam_eps: float = 1e-8
    weight_decay: float = 0.0
    gamma: float = 0.99
    """Discount per own turn."""
    gae_lambda: float = 0.95
    """GAE λ (1.0 = Monte-Carlo returns, as A3C with end-of-episode updates)."""
    entropy_coef: float = 0.01
    value_coef: float = 0.5
    reward_scale: float = 0.1
    """Rewards are multiplied by this for learning only (Coin's reward reaches 32)."""
    normalize_advantages: bool = True
    ppo_epochs: int = 4
    ppo_minibatches: int = 4
    ppo_clip: float = 0.2
    max_grad_norm: float = 0.5
    """Gradient-norm clip; 0 disables."""
    sparse_observations: bool = True
    """Compute the LSTM input projection from the observations' non-zero features only
    (:mod:`somlab.models.sparse`; the same sum, exact up to its order, ~10x fewer terms on
    the default frame). False: the dense matrix product (may be faster on a GPU)."""
    compile: str = "auto"
    """Run the hot loops (SOM's inference iteration, the LSTM cell of the learner's unroll)
    as ``torch.compile`` kernels (:mod:`somlab.models.kernels`; their gradients are written
    by hand either way, the same arithmetic up to float rounding): "on", "off", or "auto" =
    on for a run of at least :data:`COMPILE_MIN_BATCHES` batches (compiling costs seconds
    once per process; a short run stays eager). Eager, with a warning, if compiling fails."""
    device: str = "cpu"
    """"cpu" or "cuda" (never required)."""
    threads: int = DEFAULT_THREADS
    """torch intra-op threads of this process (:data:`DEFAULT_THREADS`); 0 = torch's own
    choice, every core. An execution setting, like ``device``: the run's arithmetic is the
    same up to float rounding whatever it is, and a run continued with another keeps its
    logged value."""
    time_limit_s: float = 0.0
    """Stop training after this many seconds of wall clock (0 = no limit); the run ends
    normally with a final log point and checkpoint, and ``perf/stopped_early`` = 1."""
    log_every: int = 10_000
    """Episodes between logged metric points."""
    checkpoint_every: int = 100_000
    """Episodes between checkpoints (one is always written at the end)."""
    recipe_pretrain_episodes: int = 150_000
    """Recipe: episodes on the no-overlap variant before the adversarial game (the paper
    gives no number; NOM crafts 90% by ~113k, docs/DECISIONS.md)."""
    recipe_frozen_episodes: int = 0
    """Recipe: adversarial episodes played without learning first (paper's figure: 100k)."""
    opponent_learns: bool = True
    """Recipe: does the opponent (slot 1) learn in the adversarial phases? True is the
    paper's (both learn). False freezes its network from the end of pre-training on, so that
    slot 0 learns against the opponent pre-training made (issue #29; not the paper's). For a
    learned opponent only: a scripted one (``--opponent doubled-first``) never learns."""

    def validate(self) -> None:
        if self.backend not in BACKEND_NAMES:
            raise ConfigError(
                f"train.backend must be 'pooled' or 'reference', got {self.backend!r}"
            )
        if self.algorithm not in ("ppo", "a2c"):
            raise ConfigError(f"train.algorithm must be 'ppo' or 'a2c', got {self.algorithm!r}")
        if self.batch_size < 0:
            raise ConfigError(
                f"train.batch_size must be >= 1 (or 0 = the game's default), got {self.batch_size}"
            )
        if not (self.lr > 0 and math.isfinite(self.lr)):
            raise ConfigError(f"train.lr must be a finite number > 0, got {self.lr}")
        for name in ("gamma", "gae_lambda"):
            if not 0 <= getattr(self, name) <= 1:
                raise ConfigError(f"train.{name} must be in [0, 1], got {getattr(self, name)}")
        if self.ppo_epochs < 1 or self.ppo_minibatches < 1:
            raise ConfigError("train.ppo_epochs and train.ppo_minibatches must be >= 1")
        if self.compile not in ("auto", "on", "off"):
            raise ConfigError(f"train.compile must be 'auto', 'on' or 'off', got {self.compile!r}")
        if self.device not in ("cpu", "cuda") and not self.device.startswith("cuda:"):
            raise ConfigError(f"train.device must be 'cpu' or 'cuda', got {self.device!r}")
        for name in ("log_every", "checkpoint_every"):
            if getattr(self, name) < 1:
                raise ConfigError(f"train.{name} must be >= 1 episode")
        for name in ("recipe_pretrain_episodes", "recipe_frozen_episodes", "threads"):
            if getattr(self, name) < 0:
                raise ConfigError(f"train.{name} must be >= 0")
        for name in (
            "time_limit_s",
            "entropy_coef",
            "value_coef",
            "reward_scale",
            "ppo_clip",
            "max_grad_norm",
            "adam_eps",
            "weight_decay",
        ):
            value = getattr(self, name)
            if not (value >= 0 and math.isfinite(value)):  # NaN fails the comparison
                raise ConfigError(f"train.{name} must be a finite number >= 0, got {value}")
        for name in ("adam_beta1", "adam_beta2"):
            if not 0 <= getattr(self, name) < 1:
                raise ConfigError(f"train.{name} must be in [0, 1), got {getattr(self, name)}")


@dataclass
class RunConfig:
    """One run: a game, the model(s) playing it, a seed and a budget."""

    game: str = "coin"
    model: str = "som"
    opponent: str = ""
    """Recipe: the model in slot 1 ("" = same type as ``model``)."""
    seed: int = 0
    episodes: int = 100_000
    """Training episodes (Recipe: of the adversarial game, after pre-training)."""
    game_options: GameConfig = field(default_factory=GameConfig)
    net: ModelConfig = field(default_factory=ModelConfig)
    inference: InferenceConfig = field(default_factory=InferenceConfig)
    train: TrainConfig = field(default_factory=TrainConfig)

    def __post_init__(self) -> None:
        self.validate()

    @property
    def is_scripted(self) -> bool:
        return self.model not in LEARNED_MODELS

    @property
    def opponent_model(self) -> str:
        return self.opponent or self.model

    @property
    def hidden_size(self) -> int:
        return self.net.hidden_size or HIDDEN_DEFAULT[self.game]

    @property
    def num_inference_steps(self) -> int:
        """SOM's inference steps: ``inference.num_steps``, or the game's default when 0."""
        return self.inference.num_steps or NUM_STEPS_DEFAULT[self.game]

    @property
    def batch_size(self) -> int:
        """Episodes per batch: ``train.batch_size``, or the game's default when it is 0."""
        return self.train.batch_size or BATCH_DEFAULT[self.game]

    @property
    def played_episodes(self) -> int:
        """Episodes the run plays in all (Recipe: with pre-training and frozen episodes)."""
        tc = self.train
        extra = tc.recipe_pretrain_episodes + tc.recipe_frozen_episodes
        return self.episodes + (extra if self.game == "recipe" else 0)

    def compiles(self, episodes: int | None = None) -> bool:
        """Whether the kernels run compiled (``train.compile``) for a job of ``episodes``
        (default: this run's :attr:`played_episodes`)."""
        if self.train.compile != "auto":
            return self.train.compile == "on"
        played = self.played_episodes if episodes is None else episodes
        return played >= COMPILE_MIN_BATCHES * self.batch_size

    @property
    def run_name(self) -> str:
        """The MLflow run's name, the one rule for every run (an evaluation adds ``-eval``,
        a study's trial ``-<study>-t<n>``): the model (``-vs-<opponent>`` for a Recipe
        pairing), then a part for each setting that sets the run apart from its neighbours
        in an experiment, then the seed: ``som-s0``, ``som-ninf5-s0`` (SOM's inference
        steps off the game's default), ``som-exact-s0`` (the exact posterior),
        ``nom-absframe-endreward-s0`` (the ablation's paper frame and reward timing),
        ``som-vs-doubled-first-s0`` (a scripted opponent), ``nom-vs-nom-frozenopp-s0`` (an
        opponent frozen after pre-training, ``train.opponent_learns`` false)."""
        name = self.model
        frozen_opponent = not self.train.opponent_learns
        if self.game == "recipe" and (self.opponent_model != self.model or frozen_opponent):
            name += f"-vs-{self.opponent_model}"
        parts = ["frozenopp"] if frozen_opponent else []
        if "som" in (self.model, self.opponent_model):
            if self.inference.method != "sgd":
                parts.append(self.inference.method)
            elif self.num_inference_steps != NUM_STEPS_DEFAULT[self.game]:
                parts.append(f"ninf{self.num_inference_steps}")
        options = GameConfig()
        if self.game_options.frame != options.frame:
            parts.append(f"{self.game_options.frame[:3]}frame")
        timing = f"{self.game}_reward_timing"
        if hasattr(options, timing) and getattr(self.game_options, timing) != getattr(
            options, timing
        ):
            parts.append(f"{getattr(self.game_options, timing).replace('_', '')}reward")
        return "-".join([name, *parts, f"s{self.seed}"])

    def validate(self) -> None:
        if self.game not in GAME_NAMES:
            raise ConfigError(f"unknown game {self.game!r}; choose one of {', '.join(GAME_NAMES)}")
        valid = LEARNED_MODELS + SCRIPTED_MODELS[self.game] + BOUND_MODELS.get(self.game, ())
        for role, name in (("model", self.model), ("opponent", self.opponent_model)):
            if name not in valid:
                raise ConfigError(
                    f"unknown {role} {name!r} for {self.game}; choose one of {', '.join(valid)}"
                )
        if self.opponent and self.game != "recipe":
            raise ConfigError(
                "--opponent is only for Recipe pairings; Coin plays two agents "
                "of one model and Door a pool of one model"
            )
        if self.is_scripted and self.opponent_model in LEARNED_MODELS:
            raise ConfigError(
                "a scripted player cannot be paired with a learned opponent; put the learned "
                "model in --model and the scripted player in --opponent"
            )
        if not 0 <= self.seed < 2**63:
            raise ConfigError(f"seed must be in [0, 2**63), got {self.seed}")
        if self.episodes < 1:
            raise ConfigError(f"episodes must be >= 1, got {self.episodes}")
        for section in (self.game_options, self.net, self.inference, self.train):
            section.validate()
        if not self.train.opponent_learns:
            if self.game != "recipe":
                raise ConfigError(
                    "train.opponent_learns=false is for Recipe, whose slot 1 is an opponent; "
                    f"{self.game} has none"
                )
            if self.opponent_model not in LEARNED_MODELS:
                raise ConfigError(
                    f"train.opponent_learns=false freezes a learned opponent; the scripted "
                    f"{self.opponent_model!r} never learns: drop train.opponent_learns"
                )
        if self.train.ppo_minibatches > self.batch_size:
            raise ConfigError(
                f"train.ppo_minibatches ({self.train.ppo_minibatches}) cannot exceed "
                f"the batch size ({self.batch_size}, train.batch_size)"
            )

    # -- (de)serialisation -------------------------------------------------------
    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    def flat(self) -> dict[str, Any]:
        """``{"train.lr": 1e-3, ...}``: every field, for MLflow params."""
        out: dict[str, Any] = {}
        for key, value in self.to_dict().items():
            if isinstance(value, dict):
                out.update({f"{key}.{k}": v for k, v in value.items()})
            else:
                out[key] = value
        return out

    def effective(self) -> dict[str, int]:
        """The values that 0 leaves to the game (``{"effective.batch_size": 1024, ...}``),
        logged beside the params so that the MLflow UI shows what a run used."""
        return {
            "effective.batch_size": self.batch_size,
            "effective.hidden_size": self.hidden_size,
            "effective.num_steps": self.num_inference_steps,
            "effective.compile": int(self.compiles()),
        }

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), indent=2, sort_keys=True)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> RunConfig:
        kwargs: dict[str, Any] = {}
        known = {f.name: f for f in fields(cls)}
        for key, value in data.items():
            if key not in known:
                raise ConfigError(f"unknown config field {key!r}")
            if isinstance(value, dict):
                section_cls = _SECTIONS[key]
                names = {f.name for f in fields(section_cls)}
                bad = set(value) - names
                if bad:
                    raise ConfigError(f"unknown config field {key}.{sorted(bad)[0]}")
                defaults = section_cls()
                kwargs[key] = section_cls(
                    **{
                        k: _check_type(v, getattr(defaults, k), f"{key}.{k}")
                        for k, v in value.items()
                    }
                )
            else:
                kwargs[key] = _check_type(value, known[key].default, key)
        return cls(**kwargs)


_SECTIONS = {
    "game_options": GameConfig,
    "net": ModelConfig,
    "inference": InferenceConfig,
    "train": TrainConfig,
}


def _parse_value(text: str, current: Any, name: str) -> Any:
    if isinstance(current, bool):
        low = text.strip().lower()
        if low in ("1", "true", "yes", "on"):
            return True
        if low in ("0", "false", "no", "off"):
            return False
        raise ConfigError(f"{name} expects true or false, got {text!r}")
    try:
        if isinstance(current, int):
            return _parse_int(text)
        if isinstance(current, float):
            return float(text)
    except ValueError:
        raise ConfigError(
            f"{name} expects a value of type {type(current).__name__}, got {text!r}"
        ) from None
    return text


def _parse_int(text: str) -> int:
    """An integer written as one (``9007199254740993``, ``-3``, ``1_000``) or in decimal
    notation with an integer value (``1e6``, ``16.0``), exactly: no float in between,
    which would round anything beyond 2**53. ValueError otherwise, or beyond 100 digits."""
    try:
        return int(text)
    except ValueError:
        pass
    try:
        number = decimal.Decimal(text.strip())
    except decimal.InvalidOperation:
        raise ValueError(text) from None
    if not number.is_finite() or number.adjusted() > 100 or number != number.to_integral_value():
        raise ValueError(text)
    return int(number)


def _check_type(value: Any, current: Any, name: str) -> Any:
    """A typed override (from Optuna or a dict) must have the field's type."""
    expected = type(current)
    if expected is float and isinstance(value, int) and not isinstance(value, bool):
        return float(value)
    if isinstance(value, bool) != (expected is bool) or not isinstance(value, expected):
        raise ConfigError(f"{name} expects a {expected.__name__}, got {value!r}")
    return value


def on_threads(config: RunConfig, threads: int | None) -> RunConfig:
    """``config`` trained on ``threads`` torch threads (a worker's ``--threads``, which wins
    over the runs' own ``train.threads``: an execution setting); None leaves it as it is."""
    return config if threads is None else apply_overrides(config, {"train.threads": threads})


def apply_overrides(config: RunConfig, overrides: dict[str, Any] | list[str]) -> RunConfig:
    """A new, validated config with ``section.field`` overrides applied.

    ``overrides`` is a dict (values already typed, as from Optuna) or ``["a.b=value", ...]``.
    """
    if isinstance(overrides, list):
        parsed: dict[str, Any] = {}
        for item in overrides:
            if "=" not in item:
                raise ConfigError(f"--set expects field=value, got {item!r}")
            key, text = item.split("=", 1)
            parsed[key.strip()] = text
        overrides, from_text = parsed, True
    else:
        from_text = False
    top: dict[str, Any] = {}
    per_section: dict[str, dict[str, Any]] = {}
    top_fields = {f.name for f in fields(RunConfig)}
    for key, value in overrides.items():
        if "." in key:
            section, name = key.split(".", 1)
            if section not in _SECTIONS:
                raise ConfigError(
                    f"unknown config section {section!r} in {key!r}; sections: "
                    f"{', '.join(_SECTIONS)}"
                )
            sub = getattr(config, section)
            if name not in {f.name for f in fields(sub)}:
                valid = ", ".join(f.name for f in fields(sub))
                raise ConfigError(f"unknown config field {key!r}; {section} has: {valid}")
            current = getattr(sub, name)
            per_section.setdefault(section, {})[name] = (
                _parse_value(value, current, key) if from_text else _check_type(value, current, key)
            )
        elif key in top_fields and key not in _SECTIONS:
            current = getattr(config, key)
            top[key] = (
                _parse_value(value, current, key) if from_text else _check_type(value, current, key)
            )
        else:
            raise ConfigError(f"unknown config field {key!r}; use section.field, e.g. train.lr")
    changes: dict[str, Any] = dict(top)
    for section, values in per_section.items():
        changes[section] = dataclasses.replace(getattr(config, section), **values)
    return dataclasses.replace(config, **changes)
