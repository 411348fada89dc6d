"""benchmarks/multimodal.py: the summary of run folders (fake ones, fast) and the command lines
of its runs (state+pixels and the blind state, continued with resume=true)."""

import argparse
import json

from omegaconf import OmegaConf


def fake_run(root, obs, seed, curve, camera=None, repeat=4, steps=100, wall_min=None):
    """A run folder as the recipe leaves it: config.yaml and the evaluation CSVs."""
    run = root / f"dmc_quadruped-walk-tdmpc-{obs.replace('+', '_')}-s{seed}"
    cfg = {
        "env": "dmc/quadruped-walk",
        "obs": obs,
        "camera": camera,
        "seed": seed,
        "steps": steps,
        "env_steps": None,
        "action_repeat": repeat,
        "method": {"name": "tdmpc"},
    }
    (run / "logs" / "scalars" / "eval").mkdir(parents=True)
    (run / "logs" / "scalars" / "random").mkdir(parents=True)
    OmegaConf.save(OmegaConf.create(cfg), run / "config.yaml")
    scalars = run / "logs" / "scalars"
    (scalars / "eval" / "return.csv").write_text("".join(f"{s},{v}\n" for s, v in curve))
    (scalars / "random" / "return.csv").write_text("0,10.0\n")
    if wall_min is not None:  # the loop's own accounting, logged at every evaluation
        (scalars / "eval" / "wall_min.csv").write_text(
            "".join(f"{s},{wall_min}\n" for s, _ in curve)
        )
        (scalars / "eval" / "peak_rss_mb.csv").write_text("".join(f"{s},500\n" for s, _ in curve))
    return run


def test_from_runs_tables_both_observations_side_by_side(tmp_path):
    from benchmarks import multimodal

    runs, results = tmp_path / "runs", tmp_path / "results" / "multimodal.json"
    fake_run(runs, "state", 1, [(50, 100.0), (100, 300.0)], wall_min=2.0)
    fake_run(runs, "state+pixels", 1, [(50, 200.0), (100, 600.0)], wall_min=6.0)
    fake_run(runs, "state+pixels", 2, [(50, 400.0)])  # stopped at 50 of 100 agent steps
    (runs / "not-a-run").mkdir()
    multimodal.main(["--from-runs", "--runs-dir", str(runs), "--results", str(results)])
    payload = json.loads(results.read_text())
    fused, blind = payload["rows"]  # the multi-modal row first
    assert fused["obs"] == "state+pixels" and fused["seeds"] == [1, 2]
    assert fused["returns"] == [600.0, 400.0] and fused["mean_return"] == 500.0
    assert fused["agent_steps"] == [100, 50] and fused["env_steps"] == [400, 200]
    assert fused["wall_s"] == [360.0, None] and not fused["finished"]
    assert blind["obs"] == "state" and blind["returns"] == [300.0] and blind["finished"]
    assert blind["wall_s"] == [120.0] and blind["random_return"] == 10.0
    assert len(payload["runs"]) == 3
    md = results.with_suffix(".md").read_text()
    assert (
        "| dmc/quadruped-walk | tdmpc | state+pixels | default | 2 | 50-100 (unfinished) | "
        "200-400 | s1: 600.0, s2: 400.0 | 500.0 | 10.0 | s1: 6.0, s2: - |"
    ) in md
    assert "| state | - | 1 | 100 | 400 | s1: 300.0 | 300.0 | 10.0 | s1: 2.0 |" in md


def test_runs_are_both_observations_and_continue_with_resume(tmp_path):
    from benchmarks import multimodal

    args = argparse.Namespace(
        method="tdmpc2", env="dmc/cartpole-swingup", camera="lookatcart", steps=None,
        env_steps=800, num_threads=1, extra=["batch_size=8"],
    )  # fmt: skip
    assert multimodal.OBS == ("state+pixels", "state")
    run = tmp_path / "run"
    fused = multimodal.run_command(args, "state+pixels", 3, run)
    assert "obs=state+pixels" in fused and "camera=lookatcart" in fused
    assert "env_steps=800" in fused and "seed=3" in fused and "num_threads=1" in fused
    assert "method=tdmpc2" in fused and fused[-1] == "batch_size=8"
    blind = multimodal.run_command(args, "state", 3, run)
    assert "obs=state" in blind and not any(a.startswith("camera=") for a in blind)
    (run / "checkpoint-100").mkdir(parents=True)
    assert multimodal.run_command(args, "state", 3, run)[-1] == "resume=true"
    args.env_steps = None
    assert not any("steps=" in a for a in multimodal.run_command(args, "state", 3, run))
    assert multimodal.camera_arg("3") == 3 and multimodal.camera_arg("egocentric") == "egocentric"
