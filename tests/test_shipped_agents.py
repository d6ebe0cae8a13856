"""Trained agents that ship with the results (issue #31, item 8) and the evaluation tools of
issue #29, end to end on real MLflow stores in temporary folders: a smoke-size run's networks
written by ``somlab save-agents``, then ``somlab eval FILE`` and ``somlab replay FILE`` from an
empty ``SOMLAB_HOME`` (no store appears), ``--estimate`` ablations kept out of the store,
``experiments/estimate_ablation.py``, and the new trace columns carried by ``somlab export``."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from analysis.source import ExportSource
from somlab.evaluate import evaluate, load_agents_file
from tests.cli_helpers import run_somlab
from tests.test_cli import COIN_ARGS, run_id_of

pytestmark = pytest.mark.slow
ROOT = Path(__file__).resolve().parent.parent
DOOR_ARGS = ["train", "--game", "door", "--model", "som", "--episodes", "32"]
DOOR_ARGS += ["--set", "train.batch_size=16", "--set", "train.log_every=16"]
DOOR_ARGS += ["--set", "inference.num_steps=2"]


def ok(proc: subprocess.CompletedProcess) -> str:
    assert proc.returncode == 0, f"exit {proc.returncode}\n{proc.stdout[-2000:]}\n{proc.stderr}"
    return proc.stdout


@pytest.fixture(scope="module")
def trained(tmp_path_factory: pytest.TempPathFactory) -> dict:
    """A store with a smoke Coin SOM run and a smoke Door SOM pool, and their agents files."""
    home = tmp_path_factory.mktemp("store")
    coin = run_id_of(run_somlab(home, *COIN_ARGS))
    door = run_id_of(run_somlab(home, *DOOR_ARGS))
    files = {}
    for game, run in (("coin", coin), ("door", door)):
        files[game] = home / "agents" / f"{game}-som-s0.pt"
        out = ok(run_somlab(home, "save-agents", run, "--out", str(files[game])))
        assert f"{files[game]}: {files[game].stat().st_size} bytes" in out
    files["coin32"] = home / "agents" / "coin-som-s0-f32.pt"
    ok(run_somlab(home, "save-agents", coin, "--out", str(files["coin32"]), "--dtype", "float32"))
    return {"home": home, "coin": coin, "door": door, "files": files}


def test_the_file_holds_weights_only_and_is_small(trained):
    files = trained["files"]
    shipped = torch.load(files["coin"], weights_only=True)
    assert shipped["format"] == "somlab-agents/1" and shipped["source_run"] == trained["coin"]
    assert {"optimizers", "generator_state", "torch_rng_state"}.isdisjoint(shipped)
    tensors = [t for sd in shipped["agents"] for t in sd.values()]
    assert tensors and all(t.dtype == torch.float16 for t in tensors)
    params = sum(t.numel() for t in tensors)
    # float16: 2 bytes a weight, plus the config and the archive's headers (a few kB)
    assert 2 * params < files["coin"].stat().st_size < 2 * params + 64_000
    assert files["coin32"].stat().st_size > 1.9 * files["coin"].stat().st_size
    door = torch.load(files["door"], weights_only=True)
    assert door["agent_kinds"] == ["som"] * 5 and door["net_dims"]["hidden_size"] == 128


def test_agents_from_a_file_play_as_the_run_does(trained, somlab_home, monkeypatch):
    from somlab import tracking

    monkeypatch.setenv("SOMLAB_HOME", str(trained["home"]))
    loaded = tracking.load_run(trained["coin"])
    want, want_trace = evaluate(loaded.config, loaded.agents, 16, 10_000)
    config, agents, source = load_agents_file(trained["files"]["coin32"])
    assert source == trained["coin"] and config == loaded.config
    got, got_trace = evaluate(config, agents, 16, 10_000)
    assert got == want and got_trace == want_trace  # float32: the same networks, bit for bit
    config, agents, _ = load_agents_file(trained["files"]["coin"])
    for a, b in zip(agents, loaded.agents, strict=True):  # float16: rounded weights
        for (name, p), q in zip(a.state_dict().items(), b.state_dict().values(), strict=True):
            assert p.dtype == torch.float32
            torch.testing.assert_close(p, q, rtol=1e-3, atol=1e-3, msg=name)


def test_eval_and_replay_a_file_from_an_empty_home(trained, tmp_path):
    empty = tmp_path / "fresh"
    empty.mkdir()
    coin = trained["files"]["coin"]
    out = ok(run_somlab(empty, "eval", str(coin), "--episodes", "8"))
    assert "eval/reward:" in out and "no MLflow run" in out
    folder = empty / "evals" / "coin-som-s0-s10000"
    table = json.loads((folder / "eval_trace.json").read_text())
    assert len(table["data"]) == 16 and "policy_inputs" in table["columns"]
    assert set(json.loads((folder / "metrics.json").read_text())) >= {"eval/reward"}
    door = trained["files"]["door"]
    ok(run_somlab(empty, "eval", str(door), "--episodes", "4", "--out", str(empty / "d")))
    columns = json.loads((empty / "d" / "eval_trace.json").read_text())["columns"]
    assert {"role", "goer_step", "sitter_step", "reached_goal"} <= set(columns)
    out = ok(run_somlab(empty, "replay", str(coin), "--episodes", "1", "--format", "html"))
    assert "not logged: no MLflow store" in out
    assert list((empty / "replays" / "coin-som-s0").glob("*.html"))
    assert not (empty / "mlflow.db").exists() and not (empty / "mlartifacts").exists()
    bad = empty / "not-agents.pt"
    bad.write_bytes(b"not a zip")
    proc = run_somlab(empty, "eval", str(bad), "--episodes", "2")
    assert proc.returncode == 2 and "not a somlab agents file" in proc.stderr


def test_an_estimate_ablation_stays_out_of_the_store(trained):
    from mlflow import MlflowClient

    from tests.test_cli import store_uri

    home = trained["home"]
    client = MlflowClient(store_uri(home))
    count = len(client.search_runs([e.experiment_id for e in client.search_experiments()]))
    out = ok(run_somlab(home, "eval", trained["coin"], "--episodes", "8", "--estimate", "true"))
    assert "estimate: true" in out
    table = home / "evals" / f"{trained['coin']}-s10000-estimate-true" / "eval_trace.json"
    rows = json.loads(table.read_text())
    goal, other, fed = (rows["columns"].index(c) for c in ("goal", "other_goal", "policy_inputs"))
    assert all(set(r[fed]) == {r[other]} for r in rows["data"])  # fed the true goal each turn
    after = len(client.search_runs([e.experiment_id for e in client.search_experiments()]))
    assert after == count


def test_the_estimate_ablation_script_on_a_file(trained):
    proc = subprocess.run(
        [sys.executable, str(ROOT / "experiments" / "estimate_ablation.py")]
        + [str(trained["files"]["coin"]), "--episodes", "8"],
        capture_output=True,
        text=True,
        timeout=300,
    )
    out = ok(proc)
    for mode in ("inferred (the paper's)", "true", "wrong", "uniform", "zero", "uniform-start"):
        assert f"| {mode} |" in out
    assert "were fed goal 0 on their first turn" in out and "1.000 of them" in out


def test_the_export_carries_the_new_trace_columns(trained, tmp_path):
    home = trained["home"]
    eval_id = run_id_of(run_somlab(home, "eval", trained["door"], "--episodes", "6"))
    ok(run_somlab(home, "export", "--out", str(tmp_path / "export")))
    trace = ExportSource(tmp_path / "export").eval_trace(eval_id)
    assert trace is not None and len(trace) == 12
    for column in ("role", "goer_step", "sitter_step", "reached_goal", "policy_inputs"):
        assert column in trace, column
    assert set(trace["role"]) <= {"goer", "sitter", "neither"}
    assert all(isinstance(v, list) for v in trace["policy_inputs"])
    assert trace["reached_goal"].dtype == bool


def test_eval_and_replay_on_either_backend_give_the_same(trained, tmp_path):
    """``--backend`` plays a trained run on the other backend (issue #30 item 2): the same
    metrics for a logged run, the same replay of a file; the eval run of the store
    records the backend it was played on."""
    from mlflow import MlflowClient

    from tests.test_cli import store_uri

    home, printed = trained["home"], {}
    for backend in ("pooled", "reference"):
        out = ok(run_somlab(home, "eval", trained["coin"], "--episodes", "8", "--backend", backend))
        printed[backend] = [line for line in out.splitlines() if line.startswith("eval/")]
        run = MlflowClient(store_uri(home)).get_run(out.split("run id: ")[1].split()[0])
        assert run.data.params["train.backend"] == backend
        replay = ("replay", str(trained["files"]["coin"]), "--episodes", "1", "--format", "html")
        ok(run_somlab(home, *replay, "--backend", backend, "--out", str(tmp_path / backend)))
    assert printed["pooled"] and printed["pooled"] == printed["reference"]
    pages = [(tmp_path / b / "coin-episode-000.html").read_bytes() for b in ("pooled", "reference")]
    assert pages[0] == pages[1]
    proc = run_somlab(home, "eval", trained["coin"], "--backend", "fast")
    assert proc.returncode == 2 and "invalid choice: 'fast'" in proc.stderr


def test_the_trace_tables_script_on_eval_folders(trained, tmp_path):
    for game in ("coin", "door"):
        agents = str(trained["files"][game])
        ok(run_somlab(tmp_path, "eval", agents, "--episodes", "4", "--out", str(tmp_path / game)))
    script = [sys.executable, str(ROOT / "experiments" / "trace_tables.py")]
    out = ok(
        subprocess.run(
            script + [str(tmp_path / "coin"), str(tmp_path / "door")],
            capture_output=True,
            text=True,
            timeout=300,
        )
    )
    assert f"== {tmp_path / 'coin'} (coin, 8 rows)" in out and "final_own" in out
    assert f"== {tmp_path / 'door'} (door, " in out and "SOM's accuracy by the other's role" in out
    assert "goer_step" in out  # Door's role table
    proc = subprocess.run(script + [str(tmp_path)], capture_output=True, text=True, timeout=300)
    assert proc.returncode == 2 and "no eval_trace.json in" in proc.stderr and not proc.stdout
