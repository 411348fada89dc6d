"""benchmarks/gpu.py builds each method by its recipe's builders, times updates and plans and
tabulates them; on CPU at the CPU configs (the sync check is CUDA's)."""

import json

import pytest


def test_each_method_times_updates_and_plans_on_cpu(tmp_path, lewm_tiny, tcwm_tiny, tdmpc_tiny):
    from benchmarks import gpu

    results = tmp_path / "gpu.json"
    argv = ["--scale", "cpu", "--device", "cpu", "--updates", "2", "--plans", "2"]
    argv += ["--warmup", "1", "--episodes", "4", "--data-steps", "64"]
    argv += ["--out", str(tmp_path / "runs"), "--results", str(results)]
    argv += ["--extra-tdmpc2", *[o for o in tdmpc_tiny if o != "env=Pendulum-v1"]]
    argv += ["--extra-lewm", *lewm_tiny, "--extra-tcwm", *tcwm_tiny]
    gpu.main(argv)
    rows = json.loads(results.read_text())["runs"]
    assert [r["method"] for r in rows] == ["tdmpc2", "lewm", "tcwm"]
    assert all(r["updates_per_s"] > 0 and r["plans_per_s"] > 0 for r in rows)
    assert all(r["host_syncs"] == "not checked (cpu)" and r["device"] == "cpu" for r in rows)
    assert rows[0]["batch_size"] == 16  # the tiny config's, built by the recipe's builders
    table = results.with_suffix(".md").read_text()
    assert "updates/s" in table and "| lewm | cpu | cpu |" in table


def test_a_paper_tcwm_without_dinov2_weights_is_skipped_with_the_reason(tmp_path, capsys):
    from benchmarks import gpu

    argv = ["--methods", "tcwm", "--device", "cpu", "--out", str(tmp_path)]
    with pytest.raises(SystemExit, match="no method measured"):
        gpu.main([*argv, "--results", str(tmp_path / "gpu.json")])
    assert "tcwm skipped" in capsys.readouterr().err
    assert not (tmp_path / "gpu.json").exists()
