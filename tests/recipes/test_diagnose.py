"""``tcwm-diagnose run=DIR``: one report of a run's world model on real trajectories, for a goal
recipe's run (its dataset's episodes, true proprio for the goal check) and a TD-MPC run (its
replay buffer's episodes); named errors for a folder that is not a run or has no checkpoint."""

import hashlib
import json

import pytest
import torch
from tensordict import TensorDict

from tcwm_rl.diagnostics.report import diagnose as diagnose_trajectories
from tcwm_rl.diagnostics.report import write_report
from tcwm_rl.recipes import diagnose, lewm, tcwm, tdmpc
from tcwm_rl.recipes.config import ConfigError, compose_config

NAMES = [
    "rollout error, 1 step (normalised)",
    "rollout error growth per step",
    "action sensitivity",
    "latent spread",
    "effective rank",
    "goal-distance quality",
    "neighbour retrieval",
]


def run_files(run):
    """Every file of the run folder but the report's, with its digest."""
    return {
        p: hashlib.sha256(p.read_bytes()).hexdigest()
        for p in run.rglob("*")
        if p.is_file() and "diagnostics" not in p.parts
    }


def findings(out):
    report = json.loads((out / "report.json").read_text())
    return {f["name"]: f["value"] for f in report["findings"]}, report


def test_a_lewm_run_gets_the_whole_report_with_its_goal_check(lewm_cfg, tmp_path):
    cfg = lewm_cfg("train.steps=10")
    lewm.run(cfg)
    run = tmp_path / "run"
    before = run_files(tmp_path)  # the dataset too
    diagnose.main([f"run={run}", "horizon=3"])
    assert run_files(tmp_path) == before  # the run and its data as they were
    values, report = findings(run / "diagnostics")
    assert set(NAMES) <= set(values) and report["rollout"]["horizons"] == [1, 2, 3]
    assert report["wall_s"] > 0 and report["peak_rss_mb"] > 0  # what the diagnosis took
    stages = report["stage_s"]  # and each env check of it
    assert {"interventions", "exploitation gap", "memory"} <= set(stages)
    assert sum(stages.values()) <= report["wall_s"] + 0.1
    proprio = values.pop("proprio head error, 3 steps (normalised)")
    assert proprio is None  # LeWM has no proprio head: skipped, said so
    assert values.pop("uncertainty calibration") is None  # no ensemble: skipped
    assert values.pop("exploitation gap, uncertainty-penalised planner") is None
    memory = values["memory, planning success"]  # from 1 frame and from LeWM's 3, in points
    assert -1 <= memory <= 1 and (run / "diagnostics" / "memory" / "history-1").is_dir()
    assert all(v is not None and torch.isfinite(torch.tensor(v)) for v in values.values())
    assert values["intervention error ratio"] > 0  # TwoRoom resets to the dataset's states
    assert (run / "diagnostics" / "rollout_error.png").is_file()
    text = (run / "diagnostics" / "report.md").read_text()
    assert "| action sensitivity |" in text and "recipe: lewm" in text


def test_a_tcwm_run_reads_its_proprio_head_and_its_two_input_encoder(tcwm_tiny, tmp_path):
    run = tmp_path / "run"
    overrides = [*tcwm_tiny, f"dataset.path={tmp_path / 'data'}", f"output_dir={run}"]
    tcwm.run(compose_config(tcwm.CONFIG_DIR, overrides=overrides))
    diagnose.main([f"run={run}", "horizon=2"])
    values, _ = findings(run / "diagnostics")
    assert values["proprio head error, 2 steps (normalised)"] > 0
    assert values["intervention error, intervened actions (normalised)"] > 0


def test_a_tdmpc_run_is_read_from_its_replay_buffer(tdmpc_tiny, tmp_path):
    run = tmp_path / "run"
    overrides = [*tdmpc_tiny, "steps=400", f"output_dir={run}"]
    tdmpc.run(compose_config(tdmpc.CONFIG_DIR, overrides=overrides))
    out = tmp_path / "report"
    before = run_files(run)
    diagnose.main([f"run={run}", f"out={out}", "episodes=3"])
    assert run_files(run) == before
    values, report = findings(out)
    assert report["trajectories"] == 3 and report["steps"] == 100  # Pendulum's episodes
    assert values["goal-distance quality"] is None  # no true states: skipped, said so
    assert values["neighbour retrieval"] is None
    assert values["action sensitivity"] > 0


def test_an_exact_model_reports_no_rollout_error(tmp_path):
    from tests.diagnostics.test_rollouts import model, system

    m, b, latents, actions = system()
    report = diagnose_trajectories(model(m, b), latents, actions, horizon=4, states=latents)
    values = {f.name: f.value for f in report.findings}
    assert values["rollout error, 1 step (normalised)"] < 1e-8
    assert values["goal-distance quality"] == pytest.approx(1.0)
    write_report(report, tmp_path, "exact", "a: 1")
    assert "| rollout error, 4 steps (normalised) |" in (tmp_path / "report.md").read_text()


def test_folders_that_are_not_diagnosable_are_named(tmp_path, capsys):
    with pytest.raises(SystemExit):
        diagnose.main([f"run={tmp_path}"])
    assert "config.yaml does not exist" in capsys.readouterr().err
    (tmp_path / "config.yaml").write_text("recipe: lewm\n")
    with pytest.raises(SystemExit):
        diagnose.main([f"run={tmp_path}"])
    assert "checkpoint" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        diagnose.main([f"run={tmp_path}", "horizons=3"])
    assert "takes run=DIR" in capsys.readouterr().err


@pytest.mark.parametrize("recipe", ["tdmpc", "lewm"])
def test_a_dynamics_ensemble_trains_and_reports_its_calibration(
    recipe, tdmpc_tiny, lewm_cfg, tmp_path
):
    from tcwm_rl.modules import DynamicsEnsemble

    run = tmp_path / "run"
    if recipe == "tdmpc":
        overrides = [*tdmpc_tiny, "steps=400", "model.dynamics_ensemble=3", f"output_dir={run}"]
        cfg = compose_config(tdmpc.CONFIG_DIR, overrides=overrides)
        dynamics = tdmpc.build(cfg).updater.loss.world_model.dynamics.module
        tdmpc.run(cfg)
    else:
        cfg = lewm_cfg("train.steps=10", "model.dynamics_ensemble=2")
        lewm.run(cfg)
        from tcwm_rl.recipes.goal import build_world_model, prepare_dataset

        dynamics = build_world_model(cfg, prepare_dataset(cfg, collect=False)).dynamics.module
    assert isinstance(dynamics, DynamicsEnsemble)
    assert len(dynamics.members_) == cfg.model.dynamics_ensemble
    # the checkpoint's members load into the diagnosed model, whose report reads them
    diagnose.main([f"run={run}", "horizon=2"])
    values, _ = findings(run / "diagnostics")
    assert -1 <= values["uncertainty calibration"] <= 1
    assert (run / "diagnostics" / "calibration.png").is_file()
    penalised = values["exploitation gap, uncertainty-penalised planner"]
    assert (penalised is None) == (recipe == "tdmpc")  # goal runs plan in a resettable env
    change = values.get("exploitation gap change, penalised minus plain")  # task by task
    if recipe == "lewm":
        plain = values["exploitation gap, planner's plans"]
        assert change == pytest.approx(penalised - plain, rel=1e-3, abs=1e-4)
    else:
        assert change is None
    with pytest.raises(ConfigError, match="model.dynamics_ensemble=K"):
        overrides = [*tdmpc_tiny, "uncertainty_penalty=1.0", f"output_dir={tmp_path / 'x'}"]
        tdmpc.build(compose_config(tdmpc.CONFIG_DIR, overrides=overrides))


def test_planners_compared_plan_on_the_same_noise(lewm_cfg, tmp_path):
    """The gap of one planner measured twice is the same, whatever was drawn in between:
    the plain and the penalised planner differ by the penalty alone."""
    lewm.run(lewm_cfg("train.steps=10", "model.dynamics_ensemble=2"))
    run = diagnose.load_goal_run(tmp_path / "run")
    args = (run.config, run.dataset, run.world_model, run.normalizer, 0.0, 4)
    first = diagnose.exploitation(*args)
    torch.rand(1000)
    assert diagnose.exploitation(*args).planned_gaps == first.planned_gaps


def test_shifted_data_is_another_dataset_of_the_runs_env(lewm_cfg, tmp_path, capsys):
    from tcwm_rl.recipes.goal import prepare_dataset

    lewm.run(lewm_cfg("train.steps=10"))
    shifted = tmp_path / "random-policy"
    prepare_dataset(lewm_cfg(f"dataset.path={shifted}", "dataset.policy=random", "seed=7"))
    run = tmp_path / "run"
    diagnose.main([f"run={run}", f"dataset={shifted}", f"out={tmp_path / 'shifted'}"])
    report = json.loads((tmp_path / "shifted" / "report.json").read_text())
    assert "random-policy" in report["title"] and report["trajectories"] == 10
    other = tmp_path / "small"
    prepare_dataset(lewm_cfg(f"dataset.path={other}", "model.image_size=16"))
    with pytest.raises(SystemExit):
        diagnose.main([f"run={run}", f"dataset={other}"])
    assert "image_size" in capsys.readouterr().err


def test_a_dm_control_run_gets_interventions_and_the_exploitation_gap(tdmpc_tiny, tmp_path):
    """From states its planner visits, the env's physics set to each: the planner's and random
    actions executed for real against the model's predictions, scored by its own cost."""
    run = tmp_path / "run"
    overrides = [*tdmpc_tiny, "env=dmc/cartpole-swingup", "action_repeat=8", "steps=300"]
    tdmpc.run(compose_config(tdmpc.CONFIG_DIR, overrides=[*overrides, f"output_dir={run}"]))
    before = run_files(run)
    diagnose.main([f"run={run}", f"out={tmp_path / 'report'}", "episodes=2", "tasks=4"])
    assert run_files(run) == before
    values, report = findings(tmp_path / "report")
    assert values["intervention error, logged actions (normalised)"] > 0
    assert values["intervention error ratio"] > 0
    assert "on 4 tasks" in next(
        f["reading"] for f in report["findings"] if f["name"] == "exploitation gap, planner's plans"
    )
    assert values["exploitation gap, random plans"] is not None
    assert values["exploitation gap, uncertainty-penalised planner"] is None  # no ensemble


def test_resetting_to_a_visited_state_reproduces_its_step():
    """``reset_to`` a state of a seeded episode, then the same action: the same next observation
    as the first time, reacher's target (drawn at reset, not in the physics state) included."""
    from tcwm_rl.envs import make_env
    from tcwm_rl.recipes.diagnose_online import reset_to, sim_physics

    env = make_env("dmc/reacher-easy", seed=0, action_repeat=4)
    env.set_seed(3)
    env.reset()
    for _ in range(5):
        env.rand_step()
    state = torch.as_tensor(sim_physics(env).get_state().copy())
    action = torch.full(env.action_spec.shape, 0.5)
    first = env.step(TensorDict({"action": action}))["next", "observation"]
    env.reset()  # another episode: another target
    reset_to(env, 3, state)
    assert torch.allclose(torch.as_tensor(sim_physics(env).get_state()), state.double())
    again = env.step(TensorDict({"action": action}))["next", "observation"]
    assert torch.allclose(first, again) and sim_physics(make_env("Pendulum-v1")) is None


def test_an_observation_of_a_flipped_frame_is_read():
    """Reacher's renderer hands back a view with a negative stride."""
    import numpy as np

    frame = np.arange(4 * 5 * 3, dtype=np.uint8).reshape(4, 5, 3)
    td = diagnose.observation({"pixels": frame[::-1], "proprio": np.zeros(2)})
    assert torch.equal(td["pixels"], torch.from_numpy(frame[::-1].copy()).permute(2, 0, 1))
