"""SPEC §4 metrics computed from a played batch (pure functions, no tracking)."""

from __future__ import annotations

import math

import torch

from somlab.backend.records import Rollout


def inference_outcome(
    ro: Rollout, observer_slot: int
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """For the SOM agent in ``observer_slot`` of each episode.

    Returns ``(has_estimates [B] bool, inferred [B] bool, t_inf [B] long)``: ``inferred`` =
    the estimate after the last observed action is the other's true goal; ``t_inf`` = the
    game step (1-based) of the first update of that final correct stretch (−1 if not
    inferred). SPEC §4 / paper Figures 5–6.
    """
    assert ro.estimate is not None
    T, B = ro.actions.shape
    mask = ro.step_valid & (ro.acting != observer_slot) & (ro.estimate >= 0)
    other_goal = ro.goals[:, 1 - observer_slot]
    correct = ro.estimate == other_goal[None, :]
    bad = mask & ~correct
    # suffix_bad[t] = some wrong estimate at step >= t
    suffix_bad = bad.flip(0).cummax(0).values.flip(0)
    good_from = mask & ~suffix_bad
    has = mask.any(0)
    inferred = good_from.any(0) & has
    steps = torch.arange(1, T + 1, device=ro.actions.device)[:, None].expand(T, B)
    first = torch.where(good_from, steps, torch.full_like(steps, T + 1)).min(0).values
    t_inf = torch.where(inferred, first, torch.full_like(first, -1))
    return has, inferred, t_inf


def som_slots(ro: Rollout, kinds: list[str]) -> list[int]:
    """Slots played by a SOM agent in this batch (its kinds are the same in all episodes; a
    scripted slot, agent id -1, is no agent's)."""
    ids = [int(ro.agent_ids[0, s]) for s in (0, 1)]
    return [s for s in (0, 1) if ids[s] >= 0 and kinds[ids[s]] == "som"]


def batch_metrics(game: str, ro: Rollout, kinds: list[str]) -> dict[str, float]:
    """Per-batch means of the SPEC §4 metrics, namespaced for MLflow."""
    st = ro.stats
    out: dict[str, float] = {}
    returns = ro.rewards.sum(0)  # [B, 2]
    if game == "coin":
        out["train/reward"] = st["reward"].mean().item()
        for key in ("self", "other", "neither"):
            out[f"coin/{key}"] = st[key].mean().item()
    elif game == "recipe":
        out["train/reward"] = returns[:, 0].mean().item()
        out["train/reward_opponent"] = returns[:, 1].mean().item()
        out["recipe/win"] = st["crafted"][:, 0].mean().item()
        out["recipe/win_opponent"] = st["crafted"][:, 1].mean().item()
        out["recipe/unneeded"] = st["unneeded"].mean().item()
    elif game == "door":
        out["train/reward"] = returns.mean().item()
        out["door/success"] = st["success"].mean().item()
        out["door/length"] = st["length"].mean().item()
    slots = som_slots(ro, kinds) if ro.estimate is not None else []
    if slots:
        inferred, t_infs = [], []
        for s in slots:
            has, inf, t_inf = inference_outcome(ro, s)
            inferred.append(inf[has].float())
            t_infs.append(t_inf[inf].float())
        inf_all = torch.cat(inferred)
        t_all = torch.cat(t_infs)
        out["som/inference_acc"] = inf_all.mean().item() if inf_all.numel() else math.nan
        out["som/t_inf_mean"] = t_all.mean().item() if t_all.numel() else math.nan
    if ro.pred_correct is not None and any(k in ("ipp", "spp") for k in kinds):
        pc = ro.pred_correct[~torch.isnan(ro.pred_correct)]
        if pc.numel():
            out["pred/action_acc"] = pc.mean().item()
    return out
