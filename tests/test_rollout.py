"""Playing batches (somlab.rollout.play_batch), per-slot sequences
(somlab.backend.records) and Door's agent draws."""

from __future__ import annotations

import dataclasses

import pytest
import torch
import torch.nn.functional as F

from somlab.backend.records import InferenceSettings, Rollout, learner_sequences, slot_sequences
from somlab.config import GameConfig, RunConfig
from somlab.factories import draw_agent_ids
from somlab.games import DoorGame, make
from somlab.metrics import inference_outcome
from somlab.models.agents import MODEL_KINDS, Agent
from somlab.models.inference import advance_other_state, infer_other_goal
from somlab.rollout import play_batch
from tests.models import single_thread  # noqa: F401 (autouse fixture)
from tests.models.test_inference import goal_driven_net

H = 4  # tiny hidden size


def gen(seed: int) -> torch.Generator:
    return torch.Generator().manual_seed(seed)


def agents_for(game, kinds: list[str], seed: int = 0) -> list[Agent]:
    torch.manual_seed(seed)
    return [Agent(k, game.obs_dim, game.num_goals, game.num_actions, H) for k in kinds]


def fixed_ids(B: int) -> torch.Tensor:
    return torch.tensor([0, 1]).expand(B, 2).contiguous()


FAST = InferenceSettings.of(num_steps=2, lr=0.1, temperature=1.0)


# --------------------------------------------------------------------------- play_batch


@pytest.mark.parametrize("kind", MODEL_KINDS)
def test_play_batch_coin_shapes(kind: str):
    B = 3
    game = make("coin", batch_size=B, seed=1)
    T, D, G, A = game.max_steps, game.obs_dim, game.num_goals, game.num_actions
    ro = play_batch(game, agents_for(game, [kind, kind]), fixed_ids(B), gen(0), FAST)
    assert ro.first_mover.shape == (B,)
    for name in ("acting", "actions", "logp", "values", "step_valid", "pred_correct"):
        assert getattr(ro, name).shape == (T, B), name
    assert ro.obs is None  # the default records the observations sparse only
    assert ro.dense_obs().shape == ro.obs_rows.shape == (T, B, D)
    assert ro.rewards.shape == (T, B, 2)
    assert ro.goals.shape == ro.agent_ids.shape == (B, 2)
    assert ro.actions.dtype == torch.long
    assert ((ro.actions >= 0) & (ro.actions < A)).all()
    assert (ro.logp <= 0).all()
    assert ro.step_valid.all()  # Coin never ends early
    t = torch.arange(T)[:, None]
    assert torch.equal(ro.acting, (ro.first_mover[None] + t) % 2)
    # Coin pays only at the end, the same to both slots, as the game's own stats say
    assert (ro.rewards[:-1] == 0).all()
    torch.testing.assert_close(ro.rewards.sum(0)[:, 0], ro.stats["reward"].float())
    torch.testing.assert_close(ro.rewards[-1, :, 0], ro.rewards[-1, :, 1])
    if kind in ("som", "tog"):
        assert set(ro.z_other_in) == {0, 1}
        assert all(v.shape == (T, B, G) for v in ro.z_other_in.values())
    else:
        assert ro.z_other_in == {}
    assert (ro.estimate is not None) == (kind == "som")
    if kind == "som":
        assert ro.estimate.shape == (T, B)
    for slot in (0, 1):
        seq = slot_sequences(ro, slot, G)
        K = T // 2
        assert seq.obs.shape == (K, B, D)
        assert seq.z_self.shape == (K, B, G)
        assert seq.actions.shape == seq.valid.shape == seq.rewards.shape == (K, B)
        assert seq.valid.all()


def test_tog_gets_the_true_other_goal():
    B = 6
    game = make("coin", batch_size=B, seed=2)
    G = game.num_goals
    ro = play_batch(game, agents_for(game, ["tog", "tog"]), fixed_ids(B), gen(1), FAST)
    for slot in (0, 1):
        other = F.one_hot(ro.goals[:, 1 - slot], G).float()  # [B, G]
        mine = ro.acting == slot  # [T, B]
        z = ro.z_other_in[slot]
        assert torch.equal(z[mine], other[None].expand_as(z)[mine])
        assert (z[~mine] == 0).all()  # only filled on the slot's own turns
        seq = slot_sequences(ro, slot, G)
        assert torch.equal(seq.z_other, other[None].expand_as(seq.z_other))


def test_som_estimate_filled_only_where_a_som_agent_observes():
    B = 6
    game = make("coin", batch_size=B, seed=3)
    ro = play_batch(game, agents_for(game, ["som", "nom"]), fixed_ids(B), gen(2), FAST)
    som_observes = ro.acting == 1  # slot 0 (SOM) observes slot 1's moves
    assert ((ro.estimate >= 0) == som_observes).all()
    assert set(ro.z_other_in) == {0}
    assert (ro.z_other_in[0][ro.acting == 1] == 0).all()

    game = make("coin", batch_size=B, seed=3)
    ro = play_batch(game, agents_for(game, ["nom", "nom"]), fixed_ids(B), gen(2), FAST)
    assert ro.estimate is None


def test_som_acts_on_the_argmax_of_its_latest_estimate():
    """f_self's z_other at step t is onehot(estimate made at step t-1); uniform at first."""
    B = 6
    game = make("coin", batch_size=B, seed=4)
    G = game.num_goals
    ro = play_batch(game, agents_for(game, ["som", "som"]), fixed_ids(B), gen(3), FAST)
    assert (ro.estimate >= 0).all()
    for t in range(game.max_steps):
        for b in range(B):
            s = int(ro.acting[t, b])
            expected = 0 if t == 0 else int(ro.estimate[t - 1, b])  # argmax of uniform 1/K
            torch.testing.assert_close(
                ro.z_other_in[s][t, b], F.one_hot(torch.tensor(expected), G).float()
            )


def test_zero_inference_steps_keep_the_uniform_initial_estimate():
    B = 5
    game = make("coin", batch_size=B, seed=5)
    ro = play_batch(
        game,
        agents_for(game, ["som", "som"]),
        fixed_ids(B),
        gen(4),
        dataclasses.replace(InferenceSettings.of(), num_steps=0),
    )
    # a uniform estimate (1/K everywhere) has argmax 0 at every step
    assert (ro.estimate == 0).all()
    for s in (0, 1):
        assert (ro.z_other_in[s][ro.acting == s][:, 0] == 1).all()


def test_play_batch_som_inference_equals_manual_replay():
    """Greedy play (the generator then feeds inference only), replayed step by step."""
    B, steps, lr = 6, 3, 1.0
    settings = InferenceSettings.of(num_steps=steps, lr=lr, temperature=1.0)
    game = make("coin", batch_size=B, seed=6)
    agents = agents_for(game, ["som", "nom"], seed=1)
    noise = gen(12)
    with torch.no_grad():  # large weights: estimates (and so actions) depend on every input
        for a in agents:
            for p in a.parameters():
                p.add_(torch.randn(p.shape, generator=noise))
    ro = play_batch(game, agents, fixed_ids(B), gen(7), settings, greedy=True)

    game = make("coin", batch_size=B, seed=6)
    game.reset()
    G, T = game.num_goals, game.max_steps
    som, nom = agents
    g = gen(7)
    goal = F.one_hot(game.goals, G).float()
    self_state = [som.net.initial_state(B), nom.net.initial_state(B)]
    other_h, other_c = som.net.initial_state(B)
    z = torch.full((B, G), 1.0 / G)
    estimate = torch.full((T, B), -1, dtype=torch.long)
    recorded = ro.dense_obs()  # built from the sparse rows the networks read
    with torch.no_grad():
        for t in range(T):
            acting = game.acting_agent()
            live = ~game.done
            obs = game.observe(acting)
            actions = torch.zeros(B, dtype=torch.long)
            for slot, agent in enumerate(agents):
                rows = (acting == slot).nonzero().squeeze(1)
                if rows.numel() == 0:
                    continue
                z_b = F.one_hot(z[rows].argmax(-1), G).float() if slot == 0 else None
                st = self_state[slot]
                out, new = agent.net.step(
                    obs[rows], goal[rows, slot], z_b, type(st)(st.h[rows], st.c[rows])
                )
                st.h[rows], st.c[rows] = new.h, new.c
                actions[rows] = out.logits.argmax(-1)
                if slot == 0:
                    torch.testing.assert_close(ro.z_other_in[0][t, rows], z_b)
            rows = (acting == 1).nonzero().squeeze(1)  # SOM (slot 0) observes
            if rows.numel():
                saved = type(self_state[0])(other_h[rows], other_c[rows])
                noise = torch.rand((steps, rows.numel(), G), generator=g)
                z_new = infer_other_goal(
                    som.net, obs[rows], goal[rows, 0], z[rows], saved, actions[rows],
                    noise, lr, 1.0, live=live[rows].float(),
                )  # fmt: skip
                z[rows] = z_new
                adv = advance_other_state(som.net, obs[rows], goal[rows, 0], z_new, saved)
                other_h[rows], other_c[rows] = adv.h, adv.c
                estimate[t, rows] = z_new.argmax(-1)
            assert torch.equal(recorded[t], obs)
            assert torch.equal(ro.actions[t], actions)
            game.step(actions)
    assert torch.equal(ro.estimate, estimate)
    # the check is sensitive: the estimates take every value and change within episodes
    observed = estimate[estimate >= 0]
    assert set(observed.tolist()) == set(range(G))
    changes = [len(set(estimate[estimate[:, b] >= 0, b].tolist())) > 1 for b in range(B)]
    assert sum(changes) >= B // 2


def test_som_agents_with_a_goal_driven_network_infer_each_others_goals():
    B = 16
    game = make("coin", batch_size=B, seed=7)
    agents = agents_for(game, ["som", "som"])
    ref = goal_driven_net(game.num_goals, game.num_actions, H, obs_dim=game.obs_dim)
    for a in agents:
        a.net.load_state_dict(ref.state_dict())
    ro = play_batch(game, agents, fixed_ids(B), gen(8), InferenceSettings.of(num_steps=10))
    for slot in (0, 1):
        has, inferred, t_inf = inference_outcome(ro, slot)
        assert has.all() and inferred.all()
        # the goal is read off the first observed action (game step 1 or 2)
        assert (t_inf <= 2).float().mean() >= 0.9


# --------------------------------------------------------------------------- slot_sequences


def hand_rollout(T: int, first_mover: list[int], ended_at: list[int], G: int = 3) -> Rollout:
    """A rollout whose buffers encode the step: obs[t, b, 0] = t, actions = 10 t + b, ..."""
    B = len(first_mover)
    fm = torch.tensor(first_mover)
    t = torch.arange(T)[:, None].expand(T, B)
    b = torch.arange(B)[None, :].expand(T, B)
    step_valid = t < torch.tensor(ended_at)[None, :]
    gen_ = gen(0)
    rewards = torch.randn(T, B, 2, generator=gen_) * step_valid[..., None]
    return Rollout(
        first_mover=fm,
        acting=(fm[None] + t) % 2,
        obs=torch.stack([t.float(), b.float()], -1),
        actions=10 * t + b,
        logp=-t.float() - 0.01 * b,
        values=t.float() + 0.01 * b,
        rewards=rewards,
        step_valid=step_valid,
        goals=torch.tensor([[k % G, (k + 1) % G] for k in range(B)]),
        agent_ids=torch.tensor([0, 1]).expand(B, 2).contiguous(),
        z_other_in={0: torch.rand(T, B, G, generator=gen_)},
    )


def reference_sequences(ro: Rollout, slot: int):
    """Per-episode lists: own-turn steps, turn rewards, validity, prediction targets."""
    T, B = ro.actions.shape
    out = []
    for b in range(B):
        turns = [t for t in range(T) if int(ro.acting[t, b]) == slot]
        rewards, valid, target = [], [], []
        for k, t in enumerate(turns):
            start = 0 if k == 0 else t  # the second mover's first turn collects step 0
            end = turns[k + 1] if k + 1 < len(turns) else T
            rewards.append(float(ro.rewards[start:end, b, slot].sum()))
            valid.append(bool(ro.step_valid[t, b]))
            nxt = t + 1 < T and bool(ro.step_valid[t + 1, b])
            target.append(int(ro.actions[t + 1, b]) if valid[-1] and nxt else -1)
        out.append((turns, rewards, valid, target))
    return out


@pytest.mark.parametrize("T", [6, 7])
def test_slot_sequences_against_reference(T: int):
    ro = hand_rollout(T, first_mover=[0, 1, 0, 1], ended_at=[T, T, 3, 4])
    K = (T + 1) // 2
    for slot in (0, 1):
        seq = slot_sequences(ro, slot, 3)
        assert seq.actions.shape == (K, 4)
        for b, (turns, rewards, valid, target) in enumerate(reference_sequences(ro, slot)):
            n = len(turns)
            assert n in (K, K - 1)
            # turn k of slot s is step 2k + (first_mover != s)
            offset = int(ro.first_mover[b] != slot)
            assert turns == [2 * k + offset for k in range(n)]
            assert seq.obs[:n, b, 0].tolist() == [float(t) for t in turns]
            assert seq.actions[:n, b].tolist() == [10 * t + b for t in turns]
            torch.testing.assert_close(seq.logp[:n, b], ro.logp[turns, b])
            torch.testing.assert_close(seq.values[:n, b], ro.values[turns, b])
            torch.testing.assert_close(seq.rewards[:n, b], torch.tensor(rewards))
            assert seq.valid[:n, b].tolist() == valid
            assert seq.pred_target[:n, b].tolist() == target
            if n < K:  # the slot has no last turn (odd T): padded, invalid, no reward
                assert not seq.valid[n:, b].any()
                assert (seq.rewards[n:, b] == 0).all()
                assert (seq.pred_target[n:, b] == -1).all()
            z_self = F.one_hot(ro.goals[b, slot], 3).float()
            assert torch.equal(seq.z_self[:, b], z_self[None].expand(K, -1))
        if slot == 0:
            offsets = (ro.first_mover != 0).long()
            steps = 2 * torch.arange(K)[:, None] + offsets[None]
            steps = steps.clamp(max=T - 1)
            assert torch.equal(seq.z_other, ro.z_other_in[0][steps, torch.arange(4)[None]])
        else:
            assert seq.z_other is None
    # every reward of every valid step lands in exactly one turn of that slot
    for slot in (0, 1):
        seq = slot_sequences(ro, slot, 3)
        torch.testing.assert_close(seq.rewards.sum(0), ro.rewards[:, :, slot].sum(0))


def test_slot_sequences_door_style_early_end_and_second_mover_step0_reward():
    # slot 1 moves first; slot 0 reaches its goal at step 3 (episode ends, both get +3)
    ro = hand_rollout(6, first_mover=[1], ended_at=[4], G=5)
    r = torch.zeros(6, 1, 2)
    r[0, 0, 1] = -0.1  # slot 1's turn
    r[1, 0, 0] = -0.1
    r[2, 0, 1] = -0.1
    r[3, 0, 0] = -0.1 + 3.0
    r[3, 0, 1] = 3.0
    ro.rewards = r
    s0, s1 = slot_sequences(ro, 0, 5), slot_sequences(ro, 1, 5)
    # slot 0 plays steps 1, 3, (5); slot 1 plays steps 0, 2, (4)
    assert s0.actions[:, 0].tolist() == [10, 30, 50]
    assert s1.actions[:, 0].tolist() == [0, 20, 40]
    assert s0.valid[:, 0].tolist() == [True, True, False]
    assert s1.valid[:, 0].tolist() == [True, True, False]
    torch.testing.assert_close(s0.rewards[:, 0], torch.tensor([-0.1, 2.9, 0.0]))
    torch.testing.assert_close(s1.rewards[:, 0], torch.tensor([-0.1, 2.9, 0.0]))
    assert s0.pred_target[:, 0].tolist() == [20, -1, -1]
    assert s1.pred_target[:, 0].tolist() == [10, 30, -1]

    # the second mover collects the reward of step 0 (made by the first mover)
    ro.rewards = torch.zeros(6, 1, 2)
    ro.rewards[0, 0, 0] = 5.0
    ro.rewards[1, 0, 0] = 1.0
    ro.rewards[2, 0, 0] = 0.5
    torch.testing.assert_close(slot_sequences(ro, 0, 5).rewards[:, 0], torch.tensor([6.5, 0, 0]))


class DoorAtTheDoor(DoorGame):
    """Door starting with slot 0 in its own (open) door cell, slot 1 on that door's switch:
    slot 0's "left" ends the episode, so random play ends many episodes early."""

    def _reset(self) -> None:
        super()._reset()
        self.pos[:, 0, 0] = self.goals[:, 0]
        self.pos[:, 0, 1] = 1
        self.pos[:, 1, 0] = self.goals[:, 0]
        self.pos[:, 1, 1] = self.width - 1


def test_play_batch_door_valid_steps_follow_the_episode_end():
    B = 48  # enough episodes for the step-0 end case (asserted below) to occur
    game = DoorAtTheDoor(B, seed=8)
    agents = agents_for(game, ["nom"] * 3)
    config = RunConfig(game="door", game_options=GameConfig(door_pool_size=3))
    ids = draw_agent_ids(config, B, gen(9), torch.device("cpu"))
    ro = play_batch(game, agents, ids, gen(10), FAST)
    ended = ro.stats["ended_at"]
    assert (ended < game.max_steps).sum() >= 5  # several early ends
    t = torch.arange(game.max_steps)[:, None]
    assert torch.equal(ro.step_valid, t < ended[None])
    assert (ro.rewards[~ro.step_valid] == 0).all()
    for slot in (0, 1):
        # every reward is credited to a valid turn of that slot, unless the slot never
        # played (the first mover ended the episode at step 0: nothing to credit)
        seq = slot_sequences(ro, slot, game.num_goals)
        played = seq.valid.any(0)
        credited = (seq.rewards * seq.valid).sum(0)
        torch.testing.assert_close(credited[played], ro.rewards[:, played, slot].sum(0))
    assert ((ended == 1) & (ro.first_mover == 0)).any()  # the step-0 end case occurs
    assert torch.equal(ro.agent_ids, ids)
    # each learner's sequences are the columns of the episodes it played, in either slot
    total = 0
    for i in range(3):
        seq = learner_sequences(ro, i, game.num_goals)
        parts = []
        for slot in (0, 1):
            cols = (ids[:, slot] == i).nonzero().squeeze(1)
            parts.append(slot_sequences(ro, slot, game.num_goals).actions[:, cols])
        expected = torch.cat(parts, 1)
        assert torch.equal(seq.actions, expected)
        total += seq.actions.shape[1]
    assert total == 2 * B


# --------------------------------------------------------------------------- agent draws


@pytest.mark.parametrize("pool", [2, 5])
def test_door_agent_ids_distinct_per_episode_and_within_pool(pool: int):
    config = RunConfig(game="door", game_options=GameConfig(door_pool_size=pool))
    ids = draw_agent_ids(config, 2000, gen(0), torch.device("cpu"))
    assert ids.shape == (2000, 2)
    assert (ids[:, 0] != ids[:, 1]).all()
    assert ((ids >= 0) & (ids < pool)).all()
    # every ordered pair of distinct members is drawn, roughly uniformly
    pairs = torch.bincount(ids[:, 0] * pool + ids[:, 1], minlength=pool * pool)
    expected = 2000 / (pool * (pool - 1))
    for a in range(pool):
        for b in range(pool):
            n = int(pairs[a * pool + b])
            assert n == 0 if a == b else abs(n - expected) < 0.35 * expected


def test_coin_agent_ids_are_the_two_learners():
    config = RunConfig(game="coin")
    ids = draw_agent_ids(config, 4, gen(0), torch.device("cpu"))
    assert ids.tolist() == [[0, 1]] * 4
