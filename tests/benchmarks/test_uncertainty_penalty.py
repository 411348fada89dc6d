"""benchmarks/uncertainty_penalty.py measures a goal run's ensemble planner at each penalty (0
the plain one) on the same tasks, and refuses a run without an ensemble."""

import hashlib
import json

import pytest

from tcwm_rl.recipes import lewm


def _files(folder):
    return {p: hashlib.sha256(p.read_bytes()).hexdigest() for p in folder.rglob("*") if p.is_file()}


def test_penalty_rows_on_the_same_tasks_and_an_untouched_run(lewm_cfg, tmp_path):
    from benchmarks import uncertainty_penalty

    lewm.run(lewm_cfg("train.steps=10", "model.dynamics_ensemble=2"))
    run, results = tmp_path / "run", tmp_path / "penalty.json"
    before = _files(run)
    argv = [str(run), "--penalties", "5", "--tasks", "3", "--episodes", "2"]
    uncertainty_penalty.main([*argv, "--results", str(results), "--out", str(tmp_path / "out")])
    rows = json.loads(results.read_text())["runs"]
    assert [r["penalty"] for r in rows] == [0.0, 5.0]
    assert all(r["tasks"] == 3 and r["episodes"] == 2 and r["ensemble"] == 2 for r in rows)
    assert rows[0]["random_gap"] == pytest.approx(rows[1]["random_gap"])  # the same starts
    assert rows[0]["gap"] != pytest.approx(rows[1]["gap"])  # the penalty picks other plans
    assert all(r["gap_ci"][0] <= r["gap"] <= r["gap_ci"][1] for r in rows)
    assert all(len(r["gaps"]) == 3 for r in rows)
    change, points = uncertainty_penalty.against_plain(rows[1], rows)
    paired = sum(a - b for a, b in zip(rows[1]["gaps"], rows[0]["gaps"], strict=True)) / 3
    assert float(change.split()[0]) == pytest.approx(paired, rel=1e-2, abs=1e-3)
    assert points == f"{100 * (rows[1]['success'] - rows[0]['success']):+.0f}"
    assert uncertainty_penalty.against_plain(rows[0], rows) == ("-", "-")
    table = results.with_suffix(".md").read_text()
    assert "| run | recipe |" in table and "gap minus plain's, paired" in table
    assert _files(run) == before
    more = ["--penalties", "9", "--without-plain", "--tasks", "3", "--episodes", "2"]
    uncertainty_penalty.main([str(run), *more, "--results", str(results), "--out", str(tmp_path)])
    again = json.loads(results.read_text())["runs"]
    assert [r["penalty"] for r in again] == [0.0, 5.0, 9.0] and again[:2] == rows  # kept as were
    gap_only = ["--penalties", "20", "--without-plain", "--tasks", "3", "--episodes", "0"]
    uncertainty_penalty.main(
        [str(run), *gap_only, "--results", str(results), "--out", str(tmp_path)]
    )
    last = json.loads(results.read_text())["runs"][-1]
    assert last["penalty"] == 20 and last["success"] is None and len(last["gaps"]) == 3
    change, points = uncertainty_penalty.against_plain(last, rows)
    assert change != "-" and points == "-"  # the gap's change, no success to compare


def test_a_run_without_an_ensemble_is_refused(lewm_cfg, tmp_path, capsys):
    from benchmarks import uncertainty_penalty

    lewm.run(lewm_cfg("train.steps=10"))
    with pytest.raises(SystemExit):
        uncertainty_penalty.main([str(tmp_path / "run"), "--results", str(tmp_path / "r.json")])
    assert "model.dynamics_ensemble=K" in capsys.readouterr().err
