"""``benchmarks/threads.py`` refuses bad input in one line (exit 2) and times one real cell."""

import pytest

from benchmarks.threads import parse, run_cell


@pytest.mark.parametrize(
    "argv",
    [
        ["--games", "chess"],
        ["--threads", "0"],
        ["--threads", "one"],
        ["--busy", "0"],
        ["--wait-policies", "SOMETIMES"],
        ["--batches", "0"],
    ],
)
def test_bad_input_is_refused(argv, capsys):
    with pytest.raises(SystemExit) as exit_info:
        parse(argv)
    assert exit_info.value.code == 2
    assert capsys.readouterr().err.strip().splitlines()[-1].startswith("usage:") is False


def test_one_cell_times_at_least_one_batch():
    cell = run_cell(
        "coin", "nom", 1, batches=1, cell_s=0.001, sets=("train.batch_size=32", "train.compile=off")
    )
    assert cell["batches"] == 1 and cell["steps_per_s"] > 0
    assert 0.0 <= cell["other_share"] <= 1.0


def test_the_row_beside_a_busy_process_times_both_cells():
    """``make bench``'s row beside a busy process: an idle cell and a busy one, each in
    a fresh process, and their ratio."""
    from benchmarks.threads import beside_busy

    small = ("train.batch_size=32", "train.compile=off")  # the cells' work, not their speed
    row = beside_busy("coin", "nom", 1, batches=1, cell_s=0.001, sets=small)
    assert row["idle"]["batches"] == row["busy"]["batches"] == 1
    assert row["ratio"] == row["busy"]["steps_per_s"] / row["idle"]["steps_per_s"] > 0
