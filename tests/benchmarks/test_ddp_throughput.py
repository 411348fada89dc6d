"""benchmarks/ddp_throughput.py trains one run per setting (2 DDP ranks under torchrun, one
process at 2 threads and at 1) and tabulates their per-update times and samples per second."""

import json

import pytest


@pytest.mark.slow
def test_three_settings_train_and_compare(lewm_tiny, tmp_path):
    from benchmarks import ddp_throughput

    extra = [o for o in lewm_tiny if not o.startswith(("batch_size=", "progress=", "eval."))]
    results = tmp_path / "ddp.json"
    argv = ["--updates", "6", "--log-every", "2", "--batch-size", "8"]
    argv += ["--dataset", str(tmp_path / "data"), "--out", str(tmp_path / "runs")]
    ddp_throughput.main([*argv, "--results", str(results), "--extra", *extra])
    rows = json.loads(results.read_text())["runs"]
    assert [(r["processes"], r["threads"]) for r in rows] == [(1, 2), (1, 1), (2, 1)]
    assert all(r["update_ms"] > 0 and r["updates"] == 6 for r in rows)
    ddp = rows[2]
    assert ddp["samples_per_s"] == pytest.approx(2 * 8 / (ddp["update_ms"] / 1000), rel=0.01)
    assert (tmp_path / "runs" / "lewm" / "2_DDP_processes_1_thread_each" / "eval.json").is_file()
    table = results.with_suffix(".md").read_text()
    assert "DDP share" in table and "2 DDP processes, 1 thread each" in table
