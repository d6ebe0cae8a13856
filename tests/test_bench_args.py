"""``benchmarks/run.py`` refuses counts that leave nothing to time, in one line with exit 2
(``--ref-episodes 0`` used to divide by zero after two minutes of timing)."""

import pytest

from benchmarks.run import parse


@pytest.mark.parametrize(
    "argv",
    [["--ref-episodes", "0"], ["--repeats", "0"], ["--batches", "-1"], ["--threads", "-2"]],
)
def test_counts_that_time_nothing_are_refused(argv, capsys):
    with pytest.raises(SystemExit) as exit_info:
        parse(argv)
    assert exit_info.value.code == 2
    assert f"{argv[0]} must be at least" in capsys.readouterr().err


def test_the_defaults_parse():
    args = parse([])
    assert args.repeats == 3 and args.ref_episodes == 10 and args.batches == 0
