"""Smoke test of benchmarks/throughput.py at a tiny size: both sides build, plan, update and
the report comes out (no timing claims, nothing written)."""

import json

import pytest
import torch


@pytest.fixture
def throughput(monkeypatch):
    from benchmarks import throughput
    from tcwm_rl.models import TDMPCModelSize

    monkeypatch.setitem(
        throughput.SIZES,
        "cpu",
        TDMPCModelSize(latent_dim=16, enc_dim=32, mlp_dim=32, num_q=2, num_bins=21, q_dropout=0.01),
    )
    monkeypatch.setitem(
        throughput.PLANNERS,
        "cpu",
        {"num_samples": 16, "num_elites": 4, "iterations": 2, "num_policy_samples": 4},
    )
    monkeypatch.setattr(throughput, "BATCH", 8)
    yield throughput


def test_throughput_quick_run(throughput, capsys):
    throughput.main(["--quick", "--sizes", "cpu", "--no-write"])
    out = capsys.readouterr().out
    assert "| update (model + policy, B=8, T=3) | cpu |" in out
    assert "| plan (1 obs) | cpu |" in out
    assert "Mish fwd+bwd" in out and "Mish forward, no grad" in out


def test_throughput_sanity_checks(throughput):
    rows, info = throughput.build_rows(["cpu"], quick=True)
    seen = throughput.sanity_check(rows)
    assert set(seen) == {
        "update/cpu/ours",
        "update/cpu/torchrl",
        "plan/cpu/ours",
        "plan/cpu/torchrl",
    }
    assert info["cpu"]["candidates_per_iteration"] == {"ours": 16, "torchrl": 16}
    throughput.count_work(rows)  # the same update and plan: the same floating-point work
    for row in rows:
        if row.what.startswith(("update", "plan")):
            ours, theirs = row.gflop
            assert ours > 0 and ours == pytest.approx(theirs, rel=1e-6), row.what


def test_lewm_benchmark_runs_the_recipe_and_writes_a_row(tmp_path, lewm_tiny):
    from benchmarks import goal_success

    extra = [*lewm_tiny, f"dataset.path={tmp_path / 'data'}", "train.steps=4", "eval.episodes=2"]
    row = goal_success.run_one("lewm", "tworoom", 1, extra, tmp_path / "runs")
    assert row["episodes"] == 2 and 0.0 <= row["success"] <= 1.0
    assert row["train_updates"] == 4 and row["dataset_s"] > 0
    assert 0 <= row["held_at_start"] <= 2
    assert "| lewm |  | tworoom | 1 |" in goal_success.table([row])
    again = goal_success.run_one(
        "lewm", "tworoom", 1, extra, tmp_path / "runs", reevaluate=["eval.episodes=1"]
    )
    assert again["episodes"] == 1 and again["overrides"] == [*extra, "eval.episodes=1"]
    assert again["train_updates"] == 4 and again["wall_s"] is None
    assert "| - | - |" in goal_success.table([again])


def test_tcwm_perturbation_maps_a_grid_run(tmp_path, tcwm_tiny):
    from benchmarks import tcwm_perturbation
    from tcwm_rl.recipes import tcwm
    from tcwm_rl.recipes.config import compose_config

    run = tmp_path / "run"
    overrides = [*tcwm_tiny, "frozen.output=grid", "frozen.feature_stride=8"]
    overrides += [f"dataset.path={tmp_path / 'data'}", f"output_dir={run}", "eval.episodes=1"]
    tcwm.run(compose_config(tcwm.CONFIG_DIR, overrides=overrides))
    tcwm_perturbation.main(["--run", str(run), "--out", str(tmp_path / "out"), "--tag", "t"])
    result = json.loads((tmp_path / "out" / "tcwm_perturbation_t.json").read_text())
    assert result["grid"] == [4, 4] and result["pairs"] > 0
    maps = result["maps"]
    assert set(maps) == {
        "frozen embedding (reference)",
        "whole latent",
        "z^s",
        "z^c",
        "z^s + the context it predicts",
        "z^c residual",
    }
    assert maps["whole latent"]["relative_size"] == pytest.approx(1.0)
    assert all(0.0 <= m["share_on_agent"] <= 1.0 for m in maps.values())
    # a stride-8 map is local: the frame's real change lies on the cells the agent crossed
    reference = maps["frozen embedding (reference)"]["share_on_agent"]
    assert reference > 2 * result["uniform_share"]["agent"]
    # the split swaps add up to the whole one (the decoder is linear): no bigger change
    split = maps["z^s + the context it predicts"]["relative_size"]
    assert split + maps["z^c residual"]["relative_size"] >= 1.0 - 1e-4
    assert (tmp_path / "out" / "tcwm_perturbation_t.png").is_file()
    assert "| z^s |" in (tmp_path / "out" / "tcwm_perturbation_t.md").read_text()


@pytest.mark.slow
@pytest.mark.parametrize("normalize_actions", [False, True])
def test_tworoom_wall_probe_reads_a_run(tmp_path, lewm_tiny, normalize_actions, monkeypatch):
    from benchmarks import tworoom_wall_probe
    from tcwm_rl.recipes import lewm
    from tcwm_rl.recipes.config import compose_config

    run, results = tmp_path / "run", tmp_path / "probe.json"
    overrides = [
        *lewm_tiny,
        f"dataset.path={tmp_path / 'data'}",
        f"output_dir={run}",
        "eval.episodes=1",
        f"dataset.normalize_actions={normalize_actions}",
    ]
    overrides.append("train.steps=50")
    lewm.run(compose_config(lewm.CONFIG_DIR, overrides=overrides))
    seen = []  # the blocks the probe feeds the model: z-scored for a z-scored run
    predicted_ends = tworoom_wall_probe.predicted_ends

    def spy(env, world_model, probes, frame_skip, grid, bank, normalizer=None):
        seen.append(normalizer)
        return predicted_ends(env, world_model, probes, frame_skip, grid, bank, normalizer)

    monkeypatch.setattr(tworoom_wall_probe, "predicted_ends", spy)
    tworoom_wall_probe.main(["--runs", str(run), "--label", "tiny", "--results", str(results)])
    assert seen and all((n is not None) == normalize_actions for n in seen)
    (row,) = json.loads(results.read_text())["runs"]
    # the env's own outcome: a wall push stops at the face, a door push crosses
    assert row["wall"]["true_crossing"] == 0.0 and row["door"]["true_crossing"] == 1.0
    assert row["open"]["true_crossing"] == 0.0
    for name in ("wall", "door", "open"):
        assert row[name]["probes"] > 0 and 0.0 <= row[name]["predicted_crossing"] <= 1.0
        assert row[name]["mean_error"] >= 0.0
    assert "| tiny | lewm | expert |" in results.with_suffix(".md").read_text()


def test_latent_neighbours_reads_a_run(tmp_path, lewm_tiny):
    from benchmarks import latent_neighbours
    from tcwm_rl.recipes import lewm
    from tcwm_rl.recipes.config import compose_config

    run, results = tmp_path / "run", tmp_path / "neighbours.json"
    overrides = [*lewm_tiny, f"dataset.path={tmp_path / 'data'}", f"output_dir={run}"]
    overrides += ["dataset.episodes=20", "train.steps=4", "eval.episodes=1", "eval.videos=0"]
    lewm.run(compose_config(lewm.CONFIG_DIR, overrides=overrides))
    argv = ["--runs", str(run), "--label", "tiny", "--horizon", "2", "--results", str(results)]
    latent_neighbours.main(argv)
    (row,) = json.loads(results.read_text())["runs"]
    agent = row["fields"]["agent"]
    assert row["env"] == "tworoom" and row["horizon"] == 2 and row["queries"] == 2 * (8 - 2)
    # even a barely trained conv latent tells agent positions apart better than chance
    assert agent["neighbour"] < agent["chance"]
    assert agent["after_horizon"] >= 0.0
    assert "| tiny | tworoom | agent |" in results.with_suffix(".md").read_text()


def test_goal_misses_reads_where_each_policy_ended(tmp_path, lewm_tiny):
    from benchmarks import goal_misses
    from tcwm_rl.recipes import lewm
    from tcwm_rl.recipes.config import compose_config

    run, results = tmp_path / "run", tmp_path / "misses.json"
    overrides = [*lewm_tiny, f"dataset.path={tmp_path / 'data'}", f"output_dir={run}"]
    overrides += ["dataset.episodes=20", "train.steps=2", "eval.episodes=3", "eval.videos=0"]
    lewm.run(compose_config(lewm.CONFIG_DIR, overrides=overrides))
    goal_misses.main(["--runs", str(run), "--label", "tiny", "--results", str(results)])
    (row,) = json.loads(results.read_text())["runs"]
    report = json.loads((run / "eval.json").read_text())
    assert row["env"] == "tworoom" and row["episodes"] == 3
    for policy in ("planner", "random"):
        tasks = report["tasks"][policy]
        goal = torch.tensor([t["goal_state"] for t in tasks])
        for when in ("start", "final"):
            state = torch.tensor([t[f"{when}_state"] for t in tasks])
            agent = (state[:, :2] - goal[:, :2]).norm(dim=1).median()
            got = row["policies"][policy]["fields"]["agent"][when]
            assert got == pytest.approx(float(agent), rel=1e-5)
        assert row["policies"][policy]["success_rate"] == report[policy]["success_rate"]
    assert "| tiny | tworoom | agent |" in results.with_suffix(".md").read_text()


def test_machine_line_names_the_bf16_units():
    from benchmarks.machine import cpu_vector_units, machine_description

    assert cpu_vector_units({"avx512f", "amx_bf16"}).endswith("bf16 via amx_bf16")
    assert cpu_vector_units({"avx512f"}).endswith("no AMX or AVX512-BF16")
    assert "torch" in machine_description() and "bf16" in machine_description().lower()


def test_merge_row_replaces_the_same_run_and_stamps_the_machine(tmp_path):
    from benchmarks.results_file import merge_row

    path = tmp_path / "rows.json"
    merge_row(path, {"seed": 1, "x": 1}, lambda r: r["seed"] == 1)
    merge_row(path, {"seed": 2, "x": 2, "machine": "elsewhere"}, lambda r: r["seed"] == 2)
    payload = merge_row(path, {"seed": 1, "x": 3}, lambda r: r["seed"] == 1)
    assert [(r["seed"], r["x"]) for r in payload["runs"]] == [(2, 2), (1, 3)]
    assert payload["runs"][0]["machine"] == "elsewhere"
    assert "CPU cores" in payload["runs"][1]["machine"] == payload["machine"]
    assert json.loads(path.read_text()) == payload


def test_lewm_planning_cpu_rows_plan_with_the_recipe_settings():
    from benchmarks import lewm_planning
    from tcwm_rl.modules import AdaLNZeroBlock

    for env, depth in (("tworoom", 2), ("pusht", 4)):
        model, cem = lewm_planning.cpu_setting(env)
        blocks = [m for m in model.modules() if isinstance(m, AdaLNZeroBlock)]
        assert len(blocks) == depth and not model.training
        assert cem == {"num_samples": 200, "num_elites": 20, "iterations": 8, "horizon": 5}
    frame = torch.randint(0, 255, (1, 3, 64, 64), dtype=torch.uint8)
    plan = lewm_planning.our_plan(model, frame, frame.clone(), dict(cem, iterations=1))
    assert plan()["action"].shape == (1, lewm_planning.BLOCK)  # a plan on the PushT model
