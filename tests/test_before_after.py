"""benchmarks/before_after.py: the rows it reads from benchmarks/run.py's table and the
comparison it prints (hand-made outputs in the table's format), and its one-line refusal of
a revision that is not a commit."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

from benchmarks.before_after import common_rows, compare, noise, parse_rows
from benchmarks.run import table_row
from benchmarks.throughput import BatchTiming, Measurement

ROOT = Path(__file__).resolve().parent.parent

OUTPUT = """\
game   model     B steps/batch  steps/s      (repeats)  s/batch  act%  busy%  rss MiB
-------------------------------------------------------------------------------------
coin   nom    1024       20480    {nom}  [12129-12300]     1.69    17     2       479
door   som     512       15000     {som}    [4100-4300]     3.10    40    67*      900
steps/s: env steps per second of whole training batches
coin   som    1024       20480     5000    [4900-5100]  4.10  60   1   600  exact inference
coin   tog     256        5120     7677    [7677-7677]     0.67    24     0      482  tog B=256
reference: SOM on Coin per episode: 61.7 steps/s median [61.7-61.7] over 1 x 3 episodes
"""


def output(nom: int = 12200, som: int = 4200) -> str:
    return OUTPUT.format(nom=nom, som=som)


def test_rows_are_read_with_their_labels_and_busy_share():
    rows = parse_rows(output())
    assert rows == {
        "coin nom": (12200.0, 2.0),
        "door som": (4200.0, 67.0),
        "coin som exact inference": (5000.0, 1.0),
        "coin tog tog B=256": (7677.0, 0.0),
    }


def test_a_slowdown_is_flagged_only_beyond_the_rows_noise():
    before = [parse_rows(output(nom=12000, som=4000)), parse_rows(output(nom=12000, som=4400))]
    after = [parse_rows(output(nom=10000, som=4100)), parse_rows(output(nom=10000, som=4300))]
    lines = compare(before, after)
    nom = next(line for line in lines if line.startswith("coin nom"))
    som = next(line for line in lines if line.startswith("door som"))
    assert nom.split()[-1] == "slower" and " 0.83 " in nom  # 10000/12000, noise 1.00
    assert not som.endswith("slower")  # 0.99 of before, within its rounds' 1.10 of noise
    assert lines[-1].startswith("4 rows: ratio after/before median")
    assert noise([4000, 4400]) == 1.1 and noise([5]) == 1.0


def test_a_revision_that_is_not_a_commit_is_refused_in_one_line():
    proc = subprocess.run(
        [sys.executable, str(ROOT / "benchmarks" / "before_after.py"), "--before", "no-such-rev"],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode == 2 and "is not a commit of" in proc.stderr.splitlines()[-1]
    assert not proc.stdout


def test_the_rows_that_make_bench_prints_are_read():
    """Rows written by benchmarks/run.py's own table_row, so that a change of its format
    that this script cannot read fails here."""
    m = Measurement("x", repeats=[[BatchTiming(0.5, 0.5, 20480, 1024)]] * 3, busy=[0.02, 0.5])
    text = "\n".join(
        [table_row("coin", "som", 1024, m), table_row("coin", "som", 1024, m, "exact inference")]
    )
    rows = parse_rows(text)
    assert rows == {"coin som": (20480.0, 50.0), "coin som exact inference": (20480.0, 50.0)}
    assert common_rows([rows], [rows]) == ["coin som", "coin som exact inference"]
    assert common_rows([rows], [{"coin nom": (1.0, 0.0)}]) == []
    assert not compare([rows], [rows])[-1].startswith("not compared")
