"""The PettingZoo AEC adapter (somlab.games.pettingzoo_env) on the three games."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from pettingzoo.test import api_test, seed_test

from somlab.games import GAMES, make, make_aec
from somlab.games.pettingzoo_env import AGENTS, SomlabAECEnv

NAMES = list(GAMES)

# Dict observations (observation + goal + action mask) are intended; the API test warns.
pytestmark = [
    pytest.mark.filterwarnings("ignore:Observation space for each agent probably"),
    pytest.mark.filterwarnings("ignore:Observation is not a NumPy array"),
]


def _cycles(name: str) -> int:
    """Enough AEC cycles for the API tests to play a whole episode, dead steps included."""
    return GAMES[name].max_steps + 4


@pytest.mark.parametrize("name", NAMES)
def test_api(name):
    env = make_aec(name)
    assert isinstance(env, SomlabAECEnv)
    api_test(env, num_cycles=_cycles(name))


@pytest.mark.parametrize("name", NAMES)
def test_seed(name):
    seed_test(lambda: make_aec(name), num_cycles=_cycles(name))


@pytest.mark.parametrize("name", NAMES)
def test_metadata_and_spaces(name):
    env = make_aec(name)
    game = env.game
    assert env.metadata["name"] == f"somlab_{name}_v0"
    assert env.metadata["render_modes"] == ["ansi"]
    assert env.metadata["is_parallelizable"] is False
    assert env.possible_agents == ["player_0", "player_1"]
    for agent in AGENTS:
        space = env.observation_space(agent)
        assert space is env.observation_space(agent)
        assert env.action_space(agent) is env.action_space(agent)
        assert space["observation"].shape == (game.obs_dim,)
        assert space["observation"].dtype == np.float32
        assert space["goal"].n == game.num_goals
        assert space["action_mask"].shape == (game.num_actions,)
        assert env.action_space(agent).n == game.num_actions


@pytest.mark.parametrize("name", NAMES)
def test_observe_is_the_agents_view(name):
    env = make_aec(name)
    env.reset(seed=5)
    game = env.game
    assert env.agent_selection == AGENTS[int(game.acting_agent()[0])]
    hw = game.height * game.width
    self_ch = slice(game.num_object_planes * hw, (game.num_object_planes + 1) * hw)
    other_ch = slice((game.num_object_planes + 1) * hw, (game.num_object_planes + 2) * hw)
    obs = {agent: env.observe(agent) for agent in AGENTS}
    for slot, agent in enumerate(AGENTS):
        o = obs[agent]
        assert env.observation_space(agent).contains(o)
        expected = game.observe(torch.tensor([slot]))[0].numpy()
        np.testing.assert_array_equal(o["observation"], expected)
        assert int(o["goal"]) == int(game.goals[0, slot])
        assert o["action_mask"].dtype == np.int8 and o["action_mask"].all()
    # "self" of one agent is "other" of the other.
    a, b = obs["player_0"]["observation"], obs["player_1"]["observation"]
    np.testing.assert_array_equal(a[self_ch], b[other_ch])
    np.testing.assert_array_equal(a[other_ch], b[self_ch])


@pytest.mark.parametrize("name", NAMES)
def test_random_episode_terminates_within_horizon(name):
    env = make_aec(name)
    env.reset(seed=11)
    rng = np.random.default_rng(0)
    live_steps = 0
    for _agent in env.agent_iter(max_iter=10 * env.game.max_steps):
        _, _, terminated, truncated, _ = env.last()
        assert not truncated
        if terminated:
            env.step(None)
            continue
        env.step(int(rng.integers(env.game.num_actions)))
        live_steps += 1
    assert env.agents == []
    assert 1 <= live_steps <= env.game.max_steps
    if name != "door":  # only Door may end before its horizon
        assert live_steps == env.game.max_steps


def _play_aec(name, seed, actions):
    """Plays ``actions`` in turn through the AEC API; totals of the rewards seen by last()."""
    env = make_aec(name)
    env.reset(seed=seed)
    totals = dict.fromkeys(AGENTS, 0.0)
    order = []
    i = 0
    for agent in env.agent_iter():
        _, reward, terminated, _, _ = env.last()
        totals[agent] += reward
        if terminated:
            env.step(None)
            continue
        order.append(agent)
        env.step(actions[i])
        i += 1
    return [totals[a] for a in AGENTS], order


def _play_batched(name, seed, actions):
    game = make(name, batch_size=1, seed=seed)
    game.reset()
    totals = torch.zeros(2)
    order = []
    for action in actions:
        order.append(AGENTS[int(game.acting_agent()[0])])
        result = game.step(torch.tensor([action]))
        totals += result.rewards[0]
        if bool(result.done[0]):
            break
    return totals.tolist(), order


@pytest.mark.parametrize("name", NAMES)
@pytest.mark.parametrize("seed", [0, 7, 123])
def test_rewards_match_batched_game(name, seed):
    rng = np.random.default_rng(seed)
    actions = rng.integers(GAMES[name].num_actions, size=GAMES[name].max_steps).tolist()
    aec_totals, aec_order = _play_aec(name, seed, actions)
    batched_totals, batched_order = _play_batched(name, seed, actions)
    assert aec_order == batched_order
    assert aec_totals == pytest.approx(batched_totals, abs=1e-5)


def test_door_early_termination():
    env = make_aec("door")
    env.reset(seed=2)
    game = env.game
    actor = int(game.acting_agent()[0])
    other = 1 - actor
    goal = int(game.goals[0, actor])
    # The actor two cells right of its goal, the other on the switch that opens its door.
    game.pos[0, actor] = torch.tensor([goal, 2])
    game.pos[0, other] = torch.tensor([goal, game.width - 1])
    left, stay = 2, 4
    env.step(left)  # into the (open) door
    env.step(stay)
    env.step(left)  # onto its own goal: the episode ends at step 3 of 22
    assert all(env.terminations.values()) and not any(env.truncations.values())
    assert env.agent_selection == AGENTS[other]
    _, r_other, term, trunc, info = env.last()
    assert term and not trunc
    # Rewards since it last acted: its own pass (-0.1), then the shared +3.
    assert r_other == pytest.approx(3.0 - 0.1)
    assert info == {"success": 1.0, "length": 3.0}
    with pytest.raises(ValueError):
        env.step(0)  # a finished agent may only be stepped with None
    env.step(None)
    assert env.agent_selection == AGENTS[actor]
    _, r_actor, term, _, _ = env.last()
    assert term and r_actor == pytest.approx(3.0 - 0.1)  # its last move: -0.1 and +3
    env.step(None)
    assert env.agents == []


def test_episode_stats_in_final_infos():
    env = make_aec("recipe")
    env.reset(seed=4)
    for _agent in env.agent_iter():
        _, _, terminated, _, info = env.last()
        if terminated:
            assert set(info) == {"crafted", "unneeded", "reward"}
            assert all(isinstance(v, float) for v in info.values())
            env.step(None)
        else:
            assert info == {}
            env.step(5)


def test_invalid_action_raises():
    env = make_aec("coin")
    env.reset(seed=0)
    with pytest.raises(ValueError):
        env.step(env.game.num_actions)
    with pytest.raises(ValueError):
        env.step(None)


@pytest.mark.parametrize("name", NAMES)
def test_render(name):
    env = make_aec(name, render_mode="ansi")
    env.reset(seed=3)
    env.step(0)
    text = env.render()
    game = env.game
    assert isinstance(text, str)
    assert text == game.render_text(0)
    lines = text.splitlines()
    assert len(lines) == game.height + 1
    assert all(len(line) >= game.width for line in lines[: game.height])
    assert any(ch in text for ch in "01X")


def test_render_without_mode_warns():
    env = make_aec("coin")
    env.reset(seed=0)
    with pytest.warns(UserWarning, match="render"):
        assert env.render() is None
    with pytest.raises(ValueError):
        make_aec("coin", render_mode="human")
