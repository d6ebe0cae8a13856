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
    PAPER_BUDGET,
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
from analysis.claims.bounds import (
    DOOR_PAIRS,
    RECIPE_OPPONENTS,
    RECIPE_PLAYERS,
    Bounds,
    door_sentence,
    read_bounds,
    recipe_sentence,
)
from analysis.claims.verdicts import MIN_SEEDS, STILL_MOVING, Movement
from analysis.plotting import GAME_TITLE, DrawResult, result_missing, result_paths
from analysis.runs import GAMES, MODELS, SCORE_KEY, snapshot
from analysis.source import current_source
from analysis.stats import CONFIDENCE, FINAL_FRACTION, SLOPE_POINTS, SLOPE_REACH, Final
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


def _interval(value: Final | Derived, unit: str) -> str:
    lo, hi = value.interval
    if not (math.isfinite(lo) and math.isfinite(hi)):
        return "—"
    unit = "%" if unit == "+%" else unit
    return f"[{_fmt(lo, unit)}, {_fmt(hi, unit)}]"


def _change(mv: Movement) -> str:
    """A quantity's change over its runs' last 20%, relative to its final value, as
    REPORT.md shows it: the mean over seeds and its interval, or "n/a"; "moving" where it
    still moves, "moving away from the flip" where that cannot change the verdict."""
    if not math.isfinite(mv.mean):
        return "n/a (too few points)"
    lo, hi = mv.interval
    span = f" [{100 * lo:+.1f}, {100 * hi:+.1f}]" if math.isfinite(lo) else " (1 seed)"
    state = " moving away from the flip" if mv.away else " moving" if mv.moving else ""
    return f"{100 * mv.mean:+.1f}%{span}{state}"


def _value_rows(c: Claim) -> list[str]:
    movement = c.movement()
    rows = [
        f"| quantity | paper | measured (mean ± std over seeds) | {CONFIDENCE:.0%} interval "
        "| change over the last 20% | seeds | episodes |",
        "| --- | --- | --- | --- | --- | --- | --- |",
    ]
    for name, value in c.values.items():
        unit = c.units.get(name, "")
        change = _change(movement[name]) if name in movement else "—"
        cells = (
            name,
            c.paper.get(name, "—"),
            _measured(value, unit),
            _interval(value, unit),
            change,
            _seeds(value),
            _episodes(value),
        )
        rows.append("| " + " | ".join(cell.replace("|", "\\|") for cell in cells) + " |")
    for name, value in c.deciding.items():
        if name in c.values:
            continue
        cells = (
            f"{name} (decides)",
            "—",
            _measured(value, "%" if "accuracy" in name else ""),
            _interval(value, "%" if "accuracy" in name else ""),
            _change(movement[name]) if name in movement else "—",
            _seeds(value),
            _episodes(value),
        )
        rows.append("| " + " | ".join(cell.replace("|", "\\|") for cell in cells) + " |")
    return rows


def _moving_text(c: Claim) -> str:
    """The summary's movement cell: the quantities still moving, with their change over the
    last 20% of training (those that keep the claim open where some do), else the largest
    change among the deciding ones."""
    movement = c.movement()
    if not movement:
        return "—"
    moving = {k: mv for k, mv in movement.items() if mv.unsettles}
    moving = moving or {k: mv for k, mv in movement.items() if mv.moving}
    if moving:
        return "; ".join(f"{k} {_change(mv)}" for k, mv in moving.items())
    finite = {k: mv for k, mv in movement.items() if math.isfinite(mv.mean)}
    if not finite:
        return "—"
    k, mv = max(finite.items(), key=lambda kv: abs(kv[1].mean))
    return f"level (largest: {k} {100 * mv.mean:+.1f}%)"


SUMMARY_TABLES = (
    ("", "| claim | verdict | most likely cause |"),
    ("### Paper → measured", "| claim | paper → measured (mean ± std over seeds) |"),
    (
        "### How far training went",
        "| claim | still moving? (change over the last 20% of training) | seeds "
        "| episodes read | the paper's episodes |",
    ),
)
"""The summary's three tables (title, header): narrow enough for MLflow's Markdown viewer,
which shows a wide table in a scrolling box with its columns cut."""


def _cells(cells: list[str]) -> str:
    return "| " + " | ".join(cell.replace("|", "\\|") for cell in cells) + " |"


def _short_verdict(c: Claim) -> str:
    """The verdict, with a long list of missing runs left to the claim's section."""
    if c.verdict.startswith("no data") and len(c.missing) > 1:
        return f"no data ({len(c.missing)} sets of runs missing; its section lists them)"
    return c.verdict


def _summary_rows(c: Claim) -> tuple[str, str, str]:
    """One claim's rows in the summary's three tables (:data:`SUMMARY_TABLES`): its verdict
    and cause; each quantity's paper and measured values ("; " between them: no HTML, so
    that the tables read the same in MLflow's viewer and on GitHub); what still moves, the
    seed counts, the budget the claim is read at and the paper's for its games."""

    def shown(value: Final | Derived, unit: str) -> str:
        text = _measured(value, unit)
        if isinstance(value, Derived) and math.isfinite(value.interval[0]):
            text += f", {CONFIDENCE:.0%} interval {_interval(value, unit)}"
        return text

    values = "; ".join(
        f"{name}: *{c.paper.get(name, '—')}* → {shown(value, c.units.get(name, ''))}"
        for name, value in c.values.items()
    )
    counts = sorted({len(v.seeds) for v in c.values.values()})
    seeds = "—" if not counts else "–".join(str(n) for n in dict.fromkeys((counts[0], counts[-1])))
    games = [g for g in GAMES if any(name.startswith(f"{g}/") for name in c.values)]
    games = games or [g for g in GAMES if c.claim.lower().startswith(g)] or list(GAMES)
    paper_budget = "; ".join(f"{GAME_TITLE[g]} {PAPER_BUDGET[g]}" for g in games)
    budget = c.budget_text() if c.budget else "—"
    cause = c.why.split(":", 1)[0] if c.why else "—"
    return (
        _cells([c.claim, _short_verdict(c), cause]),
        _cells([f"`{c.id}`", values or "—"]),
        _cells([f"`{c.id}`", _moving_text(c), seeds, budget, paper_budget]),
    )


def _ablation_section(claims: list[Claim]) -> list[str]:
    table = next((c.table for c in claims if c.table), [])
    lines = [
        "## Ablation: Coin with the paper's frame and reward timing",
        "",
        f"SOM and NOM trained on Coin with {PAPER_SETTING} (tag `somlab.ablation` = "
        f"`{ABLATION}`), beside the main runs, which use {DEFAULT_SETTING}. Each row: one seed, "
        "both models' train/reward at the episodes both reached, the defaults' at most at "
        "the ablation's (each run's final value, "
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


def _bounds_section(bounds: Bounds) -> list[str]:
    """The scripted bounds' tables (:mod:`analysis.claims.bounds`) and what they say."""

    def cell(x: float | None) -> str:
        return "—" if x is None else f"{x:.3f}"

    lines = [
        "## Scripted bounds on what inference can buy (not the paper's)",
        "",
        "Scripted players, played with the games' own code (`somlab/games/scripted.py`, issue "
        "#29) and run by `somlab reproduce` beside the yardsticks (tag `somlab.protocol` = "
        "`bound`); each value is the mean over a pairing's runs of each run's mean over its "
        "logged points, a Recipe pairing read from runs in either slot order. Recipe: "
        "`single-first` and `doubled-first` play greedy-own but first collect the type their "
        "recipe needs one copy (two copies) of; the `oracle` is told the other's recipe and "
        "first collects the type both recipes need. Door: `by-position` is told nothing of "
        "the other's goal: the agent nearer the doors goes to its goal, the other walks to "
        "the switch column and follows the goer's row.",
        "",
        "Recipe: the win fraction of the row's player against the column's.",
        "",
        "| player \\ opponent | " + " | ".join(RECIPE_OPPONENTS) + " |",
        "| --- " * (len(RECIPE_OPPONENTS) + 1) + "|",
    ]
    for a in RECIPE_PLAYERS:
        cells = [cell(bounds.recipe.get((a, b))) for b in RECIPE_OPPONENTS]
        lines.append(f"| {a} | " + " | ".join(cells) + " |")
    worth = bounds.recipe_worth()
    cells = [
        f"{worth[b]['worth']:+.3f} (best not told: {worth[b]['best_uninformed']})"
        if b in worth
        else "—"
        for b in RECIPE_OPPONENTS
    ]
    lines += [
        "| knowing the other's recipe is worth (oracle − the best player not told) | "
        + " | ".join(cells)
        + " |",
        "",
        recipe_sentence(bounds),
        "",
        "Door: the success fraction of a pair of one scripted player.",
        "",
        "| pair | told the other's goal | success |",
        "| --- | --- | --- |",
    ]
    for name, told in zip(DOOR_PAIRS, ("yes", "no"), strict=True):
        lines.append(f"| {name} | {told} | {cell(bounds.door.get(name))} |")
    lines += ["", door_sentence(bounds), ""]
    if bounds.missing:
        lines += ["Missing: " + "; ".join(bounds.missing), ""]
    return lines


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
    if c.why:
        lines += [f"**Why.** {c.why}", ""]
    if c.mechanism:
        lines += [f"**Mechanism (evaluation traces).** {c.mechanism}", ""]
    if c.notes:
        lines += ["**Notes.**", "", *(f"- {note}" for note in c.notes), ""]
    return lines


def _tally(claims: list[Claim]) -> list[str]:
    """One line counting the verdicts."""
    kinds = ("holds", "does not hold", "not reached", "not evidence", "no data")
    counts = {k: sum(c.verdict.startswith(k) for c in claims) for k in kinds}
    parts = [f"{n} {k}" for k, n in counts.items() if n]
    return [f"**{len(claims)} claims: {', '.join(parts)}.**", ""]


def _profile_lines() -> list[str]:
    """What the report is drawn from: the reproduce profile(s) of its runs and the episodes
    of each game's main runs."""
    m = Measurements()
    profiles: set[str] = set()
    spans = []
    for game in GAMES:
        frame = current_source().finished_runs(game, "train")
        if "tags.somlab.profile" in frame:
            profiles |= set(frame["tags.somlab.profile"].dropna().astype(str)) - {""}
        runs = m.runs[game]
        runs = runs[runs["model"].isin(MODELS)]  # the learned models, not the yardsticks
        if len(runs):
            lo, hi = int(runs["episodes"].min()), int(runs["episodes"].max())
            span = f"{lo:,}" if lo == hi else f"{lo:,}–{hi:,}"
            spans.append(f"{GAME_TITLE[game]} {span}")
    name = ", ".join(sorted(profiles)) or "none (runs not started by `somlab reproduce`)"
    return [
        f"**Profile: {name}.** Training budgets of the main runs: "
        f"{'; '.join(spans) or 'no runs'} episodes (Recipe: after pre-training).",
        "",
    ]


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
        bounds = read_bounds()
    lines = [
        "# somlab: the paper's claims beside the measurements",
        "",
        "Generated by `analysis.draw_all` from the logged runs: an MLflow store, or an export "
        "of one (`somlab export`, `somlab figures --runs`) (SPEC §6 claims, §5 figures).",
        "",
        f"Drawn on {datetime.now(UTC):%Y-%m-%d}.",
        "",
        *_profile_lines(),
        "## Summary",
        "",
        "Each claim's verdict and its most likely cause, then each quantity as *paper* → "
        "measured (mean ± std over seeds; how, in the next section), then how far training "
        "went; the claims' sections below give each quantity's seeds and episodes, and its "
        "checks.",
    ]
    rows = [_summary_rows(c) for c in claims]
    for i, (title, header) in enumerate(SUMMARY_TABLES):
        lines += ["", title, ""] if title else [""]
        lines += [header, "|" + " --- |" * (header.count(" | ") + 1)]
        lines += [row[i] for row in rows]
    lines += ["", *_tally(claims)]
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
        "- Verdicts, in this order: 'no data' if no check could be made; 'not reached at N "
        "episodes' if a curve that decides the claim still moves: its fitted change over the "
        f"last 20% of its training (at least its last {SLOPE_POINTS} logged points, within "
        f"its last {SLOPE_REACH:.0%}), relative to its final value, is beyond "
        f"{STILL_MOVING:.0%} as the mean over seeds, with a {CONFIDENCE:.0%} t interval over "
        "seeds that leaves out 0 (on one seed, the change alone; a curve too short to fit "
        "counts as moving), unless continuing that change would take each check it decides "
        "further from flipping ('moving away from the flip'; judged on claims whose every "
        "check states its bounds); "
        "the verdict says how the checks fare so far; 'not evidence' if every deciding "
        f"quantity rests on fewer than {MIN_SEEDS} seeds, or if a comparison's "
        f"{CONFIDENCE:.0%} interval over seeds holds its threshold, or a range's interval an "
        "end of the range (its seeds read both ways: the verdict names it); 'does not "
        "hold' if a check fails; "
        "'no data' if runs are missing; 'holds' otherwise. The deciding curves are the "
        "claim's measured values, and for claims on evaluation traces or spreads SOM's "
        "inference accuracy in training (rows marked 'decides'); the training-rate claim "
        f"is not judged for movement. Coin claims are measured again with {PAPER_SETTING} "
        "(section Ablation); notes under a claim say how its checks fare there.",
        f"- Intervals: Student's t interval of the mean over seeds at {CONFIDENCE:.0%}, on the "
        "per-seed values; for a derived quantity (a comparison), on its per-seed values, "
        "paired by seed at the episodes both of a seed's runs reached. With 2–3 seeds a "
        "bootstrap over seeds has 3–10 distinct resamples, so the t interval is used.",
        "",
        *_ablation_section(claims),
        *_exact_section(exact_rows),
        *_bounds_section(bounds),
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
            "still_moving": STILL_MOVING,
            "slope_points": SLOPE_POINTS,
            "slope_reach": SLOPE_REACH,
            "confidence": CONFIDENCE,
            "min_seeds": MIN_SEEDS,
            "paper_budget": PAPER_BUDGET,
            "ablation": ABLATION,
            "ninf_steps": list(NINF_STEPS),
            "score_keys": SCORE_KEY,
        },
        "claims": [c.to_dict() for c in claims],
        "exact_vs_sgd": exact_rows,
        "bounds": bounds.to_dict(),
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
