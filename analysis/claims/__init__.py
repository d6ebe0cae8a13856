"""The paper's claims (SPEC §6), each measured from the logged runs: one module per group
(:mod:`~analysis.claims.coin`, :mod:`~analysis.claims.recipe`, :mod:`~analysis.claims.door`,
:mod:`~analysis.claims.inference`, :mod:`~analysis.claims.ninf`,
:mod:`~analysis.claims.time`), on what :mod:`~analysis.claims.base` defines (the tolerances,
the quantities, :class:`Claim` and its verdict, :class:`Measurements`);
:mod:`~analysis.claims.ablation` measures them again on the ablation's runs.
:mod:`analysis.report` writes them out."""

from __future__ import annotations

from collections.abc import Callable

from analysis.claims.ablation import attach_ablation, exact_vs_sgd
from analysis.claims.base import ABLATION, Claim, Derived, Measurements
from analysis.claims.bounds import read_bounds
from analysis.claims.coin import coin_claims
from analysis.claims.door import door_claims
from analysis.claims.inference import inference_claims
from analysis.claims.ninf import ninf_claims
from analysis.claims.recipe import recipe_claims
from analysis.claims.time import time_claims
from analysis.claims.traces import Mechanisms
from analysis.claims.why import attach_mechanism, explain
from analysis.runs import snapshot

CLAIMS: tuple[Callable[[Measurements], list[Claim]], ...] = (
    coin_claims,
    recipe_claims,
    door_claims,
    inference_claims,
    ninf_claims,
    time_claims,
)
"""The claim groups, in the report's order."""


def measure_claims() -> list[Claim]:
    """Every SPEC §6 claim, measured from the current run source (with the ablation's notes)."""
    with snapshot():  # one read of each query (draw_all's snapshot, if any, is reused)
        m = Measurements()
        claims = [claim for group in CLAIMS for claim in group(m)]
        attach_ablation(claims, m, Measurements(ablation=ABLATION), CLAIMS)
        bounds = read_bounds()
        mechanisms = Mechanisms()
        for claim in claims:
            explain(claim, bounds)
            attach_mechanism(claim, mechanisms)
    return claims


__all__ = [
    "ABLATION",
    "CLAIMS",
    "Claim",
    "Derived",
    "Measurements",
    "coin_claims",
    "door_claims",
    "exact_vs_sgd",
    "inference_claims",
    "measure_claims",
    "ninf_claims",
    "recipe_claims",
    "time_claims",
]
