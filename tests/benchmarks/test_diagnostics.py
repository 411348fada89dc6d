"""benchmarks/diagnostics.py diagnoses run folders of different recipes, times each, tables
their findings side by side and reads where they meet on one env and dataset."""

import json

from tcwm_rl.recipes import lewm, tcwm
from tcwm_rl.recipes.config import compose_config


def test_two_recipes_on_one_dataset_are_compared(lewm_cfg, tcwm_tiny, tmp_path):
    from benchmarks import diagnostics

    lewm.run(lewm_cfg("train.steps=10"))
    run_tcwm = tmp_path / "tcwm-run"
    overrides = [*tcwm_tiny, f"dataset.path={tmp_path / 'data'}", f"output_dir={run_tcwm}"]
    tcwm.run(compose_config(tcwm.CONFIG_DIR, overrides=overrides))
    results = tmp_path / "diagnostics.json"
    argv = [str(tmp_path / "run"), str(run_tcwm), "--extra", "horizon=2", "tasks=2"]
    diagnostics.main([*argv, "--results", str(results)])
    rows = json.loads(results.read_text())["runs"]
    assert [r["recipe"] for r in rows] == ["lewm", "tcwm"]
    assert rows[0]["dataset"] == rows[1]["dataset"] == "data"
    assert all(r["wall_s"] > 0 and r["findings"]["action sensitivity"] > 0 for r in rows)
    assert rows[1]["findings"]["proprio head error, 2 steps (normalised)"] is not None
    text = results.with_suffix(".md").read_text()
    assert "| action sensitivity |" in text and "**tworoom**, keeps action effects" in text
    from tcwm_rl.recipes.goal import prepare_dataset

    shifted = tmp_path / "random-policy"
    prepare_dataset(lewm_cfg(f"dataset.path={shifted}", "dataset.policy=random", "seed=7"))
    diagnostics.main([str(tmp_path / "run"), "--dataset", str(shifted), "--results", str(results)])
    rows = json.loads(results.read_text())["runs"]
    assert [r["dataset"] for r in rows] == ["data", "data", "random-policy"]  # a row more
    assert (tmp_path / "run" / "diagnostics-random-policy" / "report.md").is_file()
