"""The report: each claim of SPEC §6 beside what the logged runs measure (``REPORT.md`` and
``report.json`` beside the figures).

Every claim quotes the paper's sentence and gives, for each quantity, the paper's value, the
measured value ± the std over seeds, the seeds and the episodes. Quantities are

- *measured* (:class:`~analysis.stats.Final`): a run's final value
  (:func:`analysis.stats.final_value`: the mean of its last 10% of logged points of the
  metric); over seeds, the mean and the sample std;
- *derived* (:class:`Derived`): computed from measured ones (a difference, a relative
  margin, a gain, an episode count, a fraction of evaluation episodes). Its value is computed
  from the inputs' means (or the pooled episodes), and that is what the checks use; its ± is
  the sample std of the same quantity computed seed by seed, where the inputs pair by seed.

Each claim has named checks; its verdict is

- "does not hold" when a check that could be made fails,
- "no data (missing: ...)" when every check made passes but some runs it needs are absent
  (or none could be made),
- "holds" when every check passes and nothing is missing.

The tolerances that turn the paper's words into checks are the constants below. Claims about
Coin are measured a second time on the ablation runs (SOM and NOM with the paper's frame and
reward timing, tag ``somlab.ablation``): where a check holds only with somlab's defaults, the
report says so under the claim.
"""

from __future__ import annotations

import importlib
import json
import math
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

from analysis.claims import measure_claims
from analysis.claims.ablation import exact_vs_sgd, seed_wins
from analysis.claims.base import (
    ABLATION,
    ABOUT_EQUAL,
    CLEAR_MARGIN,
    COINCIDE,
    DEFAULT_SETTING,
    FEW,
    FINAL_TEXT,
    GAIN_SLACK,
    LEVEL_FRACTION,
    PAPER_GAIN_1_5,
    PAPER_GAIN_10_20,
    PAPER_SETTING,
    RANGE_SLACK,
    TIE,
    WITHIN_5_TARGET,
    Claim,
    Derived,
    Measurements,
    main_steps,
)
from analysis.plotting import DrawResult, result_missing, result_paths
from analysis.runs import (
    SCORE_KEY,
    snapshot,
)
from analysis.stats import (
    FINAL_FRACTION,
    Final,
)
from somlab.config import NINF_STEPS

# ----------------------------------------------------------------------------- writing


def _fmt(x: float, unit: str = "") -> str:
    """A number as REPORT.md shows it (see :attr:`Claim.units`)."""
    if not isinstance(x, int | float) or not math.isfinite(x):
        return "n/a"
    if unit == "%":
        return f"{100 * x:.1f}%"
    if unit == "+%":
        return f"{100 * x:+.2f}%"
    if unit == "ep":
        return f"{x:,.0f}"
    return f"{x:,.1f}" if abs(x) >= 100 else f"{x:.3f}"


def _measured(value: Final | Derived, unit: str) -> str:
    std = value.std if len(value.seeds) > 1 else math.nan
    spread = _fmt(std, "%" if unit == "+%" else unit) if math.isfinite(std) else "—"
    if unit in ("%", "+%") and math.isfinite(std):
        spread = spread.rstrip("%") + " pts"
    text = f"{_fmt(value.mean, unit)} ± {spread}"
    note = getattr(value, "note", "")
    return f"{text} ({note})" if note else text


def _seeds(value: Final | Derived) -> str:
    seeds = list(value.seeds)
    return f"{len(seeds)} ({', '.join(str(s) for s in seeds)})" if seeds else "0"


def _episodes(value: Final | Derived) -> str:
    if not value.episodes:
        return "—"
    lo, hi = min(value.episodes), max(value.episodes)
    return f"{lo:,}" if lo == hi else f"{lo:,}–{hi:,}"


def _value_rows(c: Claim) -> list[str]:
    rows = [
        "| quantity | paper | measured (mean ± std over seeds) | seeds | episodes |",
        "| --- | --- | --- | --- | --- |",
    ]
    for name, value in c.values.items():
        unit = c.units.get(name, "")
        cells = (name, c.paper.get(name, "—"), _measured(value, unit))
        name, paper, measured = (cell.replace("|", "\\|") for cell in cells)
        rows.append(f"| {name} | {paper} | {measured} | {_seeds(value)} | {_episodes(value)} |")
    return rows


def _summary_row(c: Claim) -> str:
    """One claim in the summary: its verdict, and each quantity's paper and measured values
    (``<br>`` between them); the range of seed counts and of episodes over the quantities."""
    values = "<br>".join(
        f"{name}: *{c.paper.get(name, '—')}* → {_measured(value, c.units.get(name, ''))}"
        for name, value in c.values.items()
    )
    counts = sorted({len(v.seeds) for v in c.values.values()})
    seeds = "—" if not counts else "–".join(str(n) for n in dict.fromkeys((counts[0], counts[-1])))
    episodes = [e for v in c.values.values() for e in v.episodes]
    span = "—"
    if episodes:
        lo, hi = min(episodes), max(episodes)
        span = f"{lo:,}" if lo == hi else f"{lo:,}–{hi:,}"
    cells = [c.claim, c.verdict, values or "—", seeds, span]
    return "| " + " | ".join(cell.replace("|", "\\|") for cell in cells) + " |"


def _ablation_section(claims: list[Claim]) -> list[str]:
    table = next((c.table for c in claims if c.table), [])
    lines = [
        "## Ablation: Coin with the paper's frame and reward timing",
        "",
        f"SOM and NOM trained on Coin with {PAPER_SETTING} (tag `somlab.ablation` = "
        f"`{ABLATION}`), beside the main runs, which use {DEFAULT_SETTING}. Each row: one seed, "
        "both models' train/reward at the episodes both reached (each run's final value, "
        f"the mean of its last {FINAL_FRACTION:.0%} of logged points, up to that count).",
        "",
    ]
    if not any(r["setting"] == "paper" for r in table):
        lines += [
            f"No finished Coin runs of SOM and NOM tagged `somlab.ablation` = "
            f"`{ABLATION}` on a common seed.",
            "",
        ]
    if table:
        lines += [
            "| setting | seed | episodes | SOM reward | NOM reward | SOM − NOM |",
            "| --- | --- | --- | --- | --- | --- |",
        ]
        names = {"defaults": DEFAULT_SETTING, "paper": PAPER_SETTING}
        for r in table:
            lines.append(
                f"| {names[r['setting']]} | {r['seed']} | {r['episodes']:,} | "
                f"{_fmt(r['som'])} | {_fmt(r['nom'])} | {r['som_minus_nom']:+.3f} |"
            )
        lines += [
            "",
            f"- defaults: {seed_wins(table, 'defaults')}",
            f"- paper's setting: {seed_wins(table, 'paper')}",
            "",
        ]
    return lines


def _exact_section(rows: list[dict[str, Any]]) -> list[str]:
    lines = [
        "## SOM-exact against SOM on Coin (not the paper's)",
        "",
        'SOM-exact (`inference.method = "exact"`, docs/DECISIONS.md) keeps the posterior '
        "over the other's goal under the agent's own network, where SOM takes gradient steps "
        "on its estimate; the policy and the learning are SOM's. It shows how far SOM's "
        "inference is from the best its own network allows. Each row: one seed, both runs "
        "at the episodes both reached (final values up to that count) in training: reward, "
        "inference accuracy, t_inf (the mean over the inferred episodes) and episodes/s, the "
        "training rate (the median over its log intervals up to that count); then the "
        "fraction inferred and t_inf of each run's evaluation traces, "
        "played at its final checkpoint (t_inf over the episode-slots inferred; '—' where "
        "the two runs' budgets differ or a run has no evaluation yet).",
        "",
    ]
    if not rows:
        return [*lines, "No seed with finished Coin runs of both SOM and SOM-exact.", ""]
    lines += [
        "| seed | episodes | reward SOM | reward exact | accuracy SOM | accuracy exact "
        "| t_inf SOM | t_inf exact | episodes/s SOM | episodes/s exact "
        "| eval inferred SOM | eval inferred exact | eval t_inf SOM | eval t_inf exact |",
        "| --- " * 14 + "|",
    ]

    def cell(x: float | None, unit: str = "") -> str:
        return "—" if x is None else _fmt(x, unit)

    for r in rows:
        cells = [str(r["seed"]), f"{r['episodes']:,}"]
        for label, unit in (
            ("reward", ""),
            ("accuracy", "%"),
            ("t_inf_train", ""),
            ("episodes_per_s", ""),
            ("inferred", "%"),
            ("t_inf", ""),
        ):
            cells += [cell(r[f"{label}_sgd"], unit), cell(r[f"{label}_exact"], unit)]
        lines.append("| " + " | ".join(cells) + " |")
    return [*lines, ""]


def _title(name: str) -> str:
    try:
        return importlib.import_module(f"analysis.{name}").TITLE
    except (ImportError, AttributeError):
        return name


def _claim_lines(c: Claim) -> list[str]:
    lines = [f"### `{c.id}`: {c.verdict}", "", f"**Paper.** {c.claim}", ""]
    if c.quote:
        lines += [f"> {c.quote}", ""]
    lines += [f"**Measured.** {c.measurement}", ""]
    if c.values:
        lines += [*_value_rows(c), ""]
    if c.checks:
        lines += [f"- {'✓' if ok else '✗'} {name}" for name, ok in c.checks.items()]
        lines.append("")
    if c.missing:
        lines += ["Missing: " + "; ".join(c.missing), ""]
    if c.ablation is not None:
        a = c.ablation
        lines += [f"**With {PAPER_SETTING}** (ablation `{ABLATION}`):", ""]
        if a.values:
            lines += [*_value_rows(a), ""]
        lines += [f"- {'✓' if ok else '✗'} {name}" for name, ok in a.checks.items()]
        lines.append("")
    if c.notes:
        lines += ["**Notes.**", "", *(f"- {note}" for note in c.notes), ""]
    return lines


def write_report(
    out_dir: Path | str, results: dict[str, DrawResult], claims: list[Claim] | None = None
) -> Path:
    """Writes ``REPORT.md`` and ``report.json`` into ``out_dir``; returns the REPORT.md path.

    ``results`` maps figure names to what their ``draw`` returned; ``claims`` defaults to
    :func:`measure_claims` (read from the current run source)."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    with snapshot():  # one read of the store for the claims and the table
        claims = measure_claims() if claims is None else claims
        exact_rows = exact_vs_sgd(Measurements())
    lines = [
        "# somlab: the paper's claims beside the measurements",
        "",
        "Generated by `analysis.draw_all` from the logged runs: an MLflow store, or an export "
        "of one (`somlab export`, `somlab figures --runs`) (SPEC §6 claims, §5 figures).",
        "",
        f"Drawn on {datetime.now(UTC):%Y-%m-%d}.",
        "",
        "## Summary",
        "",
        "Each quantity as *paper* → measured (mean ± std over seeds; how, in the next "
        "section); the claims' sections below give each quantity's seeds and episodes, and "
        "its checks.",
        "",
        "| claim | verdict | paper → measured | seeds | episodes |",
        "| --- | --- | --- | --- | --- |",
    ]
    lines += [_summary_row(c) for c in claims]
    lines += [
        "",
        "## How it is measured",
        "",
        "- Runs: FINISHED training runs of each game's experiment, Optuna trials (tag "
        "`somlab.study`) and ablation runs (tag `somlab.ablation`) excluded. Figure 7 and the "
        "inference-steps claims use the runs tagged `somlab.sweep` = `ninf`; everything else "
        "uses the other runs plus the sweep's "
        f"points at the game's default number of steps ({main_steps()}; the main SOM runs). "
        "Of several runs with the same "
        "model(s), seed and inference steps, the latest started is used. Evaluation traces: "
        "every FINISHED eval run of those SOM training runs, pooled.",
        f"- {FINAL_TEXT[0].upper() + FINAL_TEXT[1:]}; ± is the sample standard deviation "
        "(ddof = 1) over seeds ('—' for one seed). Episodes are the runs' last logged episode "
        "counts (for evaluation traces: the training budget of the evaluated runs).",
        "- Derived quantities (differences, margins, gains, episode counts, fractions of "
        "evaluation episodes): the value is computed from the inputs' means (or the pooled "
        "evaluation episodes) and is what the checks use; ± is the std of the same quantity "
        "computed seed by seed, where the inputs pair by seed. Percent-point spreads are 'pts'.",
        "- Curves: each seed interpolated onto a common episode grid over the range all seeds "
        "cover; mean ± std band over seeds. Yardsticks: the mean over a scripted player's runs "
        "of each run's mean over all its logged points.",
        f"- Tolerances: 'about as many' = within {ABOUT_EQUAL:.0%} of the larger, 'clearly "
        f"more' / 'not as many' = by at least that, 'slightly' = by less; 'few' = at most "
        f"{FEW:.0%} of Self; stated values and ranges widened by {RANGE_SLACK * 100:.0f} "
        f"points; 'tie' = within {TIE * 100:.0f} points; 'clearly' (win fractions) = by "
        f"{CLEAR_MARGIN * 100:.0f} points; the 6.9% gain within {GAIN_SLACK * 100:.0f} points; "
        f"'reaches its level' = stays above {LEVEL_FRACTION:.0%} of its rise; 'coincides' = "
        f"within {COINCIDE:.0%} of the training episodes.",
        "- Verdicts: 'does not hold' if any check that could be made fails; 'no data' if the "
        "checks made pass but runs are missing; 'holds' otherwise. Coin claims are measured "
        f"again with {PAPER_SETTING} (section Ablation); notes under a claim say how its "
        "checks fare there.",
        "",
        *_ablation_section(claims),
        *_exact_section(exact_rows),
        "## Claims",
        "",
    ]
    for c in claims:
        lines += _claim_lines(c)
    lines += ["## Figures", ""]
    for name, result in results.items():
        lines += [f"### {_title(name)}", ""]
        pngs = [p for p in result_paths(result) if p.suffix == ".png"]
        for png in pngs:
            lines += [f"![{name}]({png.name})", ""]
        if not pngs:
            lines += ["Not drawn.", ""]
        if result_missing(result):
            lines += ["Lacks: " + "; ".join(result_missing(result)), ""]
    path = out / "REPORT.md"
    path.write_text("\n".join(lines))
    data = {
        "definitions": {
            "final_fraction": FINAL_FRACTION,
            "final": FINAL_TEXT,
            "std": "sample standard deviation over seeds (ddof=1; null for one seed)",
            "derived": "value from the inputs' means; std of the per-seed values",
            "about_equal": ABOUT_EQUAL,
            "few": FEW,
            "range_slack": RANGE_SLACK,
            "tie": TIE,
            "clear_margin": CLEAR_MARGIN,
            "within_5_target": WITHIN_5_TARGET,
            "paper_gain_1_5": PAPER_GAIN_1_5,
            "paper_gain_10_20": PAPER_GAIN_10_20,
            "gain_slack": GAIN_SLACK,
            "level_fraction": LEVEL_FRACTION,
            "coincide": COINCIDE,
            "ablation": ABLATION,
            "ninf_steps": list(NINF_STEPS),
            "score_keys": SCORE_KEY,
        },
        "claims": [c.to_dict() for c in claims],
        "exact_vs_sgd": exact_rows,
        "figures": {
            name: {
                "paths": [p.name for p in result_paths(r)],
                "missing": result_missing(r),
            }
            for name, r in results.items()
        },
    }
    (out / "report.json").write_text(json.dumps(data, indent=2, allow_nan=False))
    return path
