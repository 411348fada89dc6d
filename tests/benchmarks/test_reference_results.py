"""benchmarks/reference_results.py: runs' evaluations at the reference's step, in its unit, next
to the reference's per-seed results; a run short of the step is reported, not averaged."""

import json

from tcwm_rl.recipes import tdmpc
from tcwm_rl.recipes.config import compose_config


def test_rows_at_the_references_step_and_unit(tmp_path, tdmpc_tiny, monkeypatch):
    from benchmarks import reference_results

    reference = {"unit": "env_steps", "step": 400, "returns": [-100.0, -300.0], "source": "test"}
    monkeypatch.setitem(reference_results.REFERENCE, ("tdmpc2", "Pendulum-v1"), reference)
    runs = []
    for seed, steps in ((1, 200), (2, 100)):  # action repeat 2: 400 env steps, and 200
        run = tmp_path / f"s{seed}"
        overrides = [*tdmpc_tiny, f"seed={seed}", f"steps={steps}", f"output_dir={run}"]
        tdmpc.run(compose_config(tdmpc.CONFIG_DIR, overrides=overrides))
        runs.append(run)
    results = tmp_path / "reference.json"
    argv = ["--method", "tdmpc2", "--env", "Pendulum-v1", "--results", str(results)]
    reference_results.main([*map(str, runs), *argv])
    (row,) = json.loads(results.read_text())["runs"]
    first, short = row["runs"]
    assert first["return"] is not None and first["episodes"] == 1
    assert short["return"] is None and short["reached"] == 200
    assert row["mean"] is None and row["within_band"] is None and row["reference_mean"] == -200
    reference_results.main([str(runs[0]), *argv])  # the same key: the row replaced
    (row,) = json.loads(results.read_text())["runs"]
    assert row["mean"] == first["return"] and row["ratio"] == first["return"] / -200
    assert "| tdmpc2 | Pendulum-v1 | 0.4k env steps |" in results.with_suffix(".md").read_text()
