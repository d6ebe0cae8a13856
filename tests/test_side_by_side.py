"""experiments/side_by_side.py's input: a companion or target is GAME:MODEL or none, and bad
input is one line and exit status 2 before anything trains (a cell trains for tens of
seconds, so the measurement itself is run by hand: docs/PERFORMANCE.md)."""

from __future__ import annotations

import pytest

from tests.scripts import load_script


def script():
    return load_script("side_by_side")


def test_a_cell_is_game_and_model_or_none():
    s = script()
    assert s.spec("door:ipp") == ("door", "ipp") and s.spec("none") is None
    for bad in ("door", "door:xyz", "chess:som", ""):
        with pytest.raises(ValueError):
            s.spec(bad)
    argv = s.train_argv("recipe", "som", 8192, 1024)
    assert argv[argv.index("--opponent") + 1] == "nom" and "train.threads=1" in argv


@pytest.mark.parametrize(
    "argv, says",
    [
        (["--target", "none"], "--target cannot be none"),
        (["--beside", "none,coin:xyz"], "got 'coin:xyz'"),
        (["--episodes", "100", "--log-every", "64"], "at least 3 x --log-every"),
        (["--repeats", "0"], "--repeats must be >= 1"),
    ],
)
def test_bad_input_is_one_line_and_exit_2(argv, says, capsys):
    assert script().main(argv) == 2
    err = capsys.readouterr().err
    assert says in err and err.strip().count("\n") == 0
