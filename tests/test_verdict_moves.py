"""experiments/verdict_moves.py on the committed quick and overnight reports: one row per
claim, the verdict on each side and which way it moved; unreadable input is one line, exit 2."""

from __future__ import annotations

from pathlib import Path

from tests.scripts import load_script

RESULTS = Path(__file__).resolve().parents[1] / "docs" / "results"


def load():
    return load_script("verdict_moves")


def test_each_claim_says_which_way_its_verdict_moved(capsys):
    vm = load()
    quick, overnight = RESULTS / "quick" / "report.json", RESULTS / "overnight" / "report.json"
    assert vm.main([str(quick), str(overnight)]) == 0
    rows = capsys.readouterr().out.splitlines()[1:]
    assert len(rows) == 25
    row = next(r for r in rows if r.startswith("recipe-som-wins "))
    assert row.endswith("not reached (fails so far) → does not hold")  # 10k: too short
    assert vm.kind("not reached at Coin 700,416; Recipe 100,352 episodes (holds so far)") == (
        "not reached (holds so far)"
    )


def test_an_unreadable_report_is_one_line_and_exit_2(tmp_path, capsys):
    vm = load()
    bad = tmp_path / "report.json"
    bad.write_text("{")
    assert vm.main([str(bad), str(bad)]) == 2
    assert len(capsys.readouterr().err.strip().splitlines()) == 1
