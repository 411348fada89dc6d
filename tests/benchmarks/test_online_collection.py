"""benchmarks/online_collection.py times collection (random and planner actions) and a whole
short training run at 1 and 2 env worker processes, and tabulates them against 1 worker."""

import json

import pytest


@pytest.mark.slow
def test_one_and_two_workers_collect_and_train(tdmpc_tiny, tmp_path):
    from benchmarks import online_collection

    extra = [o for o in tdmpc_tiny if not o.startswith(("env=", "num_threads=", "progress="))]
    results = tmp_path / "collection.json"
    argv = ["--env", "Pendulum-v1", "--frames", "16", "--loop-steps", "40"]
    argv += ["--pretrain-updates", "2", "--out", str(tmp_path / "runs")]
    online_collection.main([*argv, "--results", str(results), "--extra", *extra])
    rows = json.loads(results.read_text())["runs"]
    whats = ("collection, random actions", "collection, planner actions", "whole training run")
    assert {(r["what"], r["workers"]) for r in rows} == {(w, k) for w in whats for k in (1, 2)}
    assert all(r["env_frames_per_s"] > 0 for r in rows)
    assert all(r["agent_steps"] >= 16 for r in rows if r["what"] != whats[2])
    trained = [r for r in rows if r["what"] == whats[2]]
    assert all(r["agent_steps"] == 40 for r in trained)
    assert (tmp_path / "runs" / "train-2" / "config.yaml").is_file()
    table = results.with_suffix(".md").read_text()
    assert "vs 1 worker" in table and "--workers 2" in rows[-1]["command"]
