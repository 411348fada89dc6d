"""End to end: a short TD-MPC2 run and a short TD-MPC run on an easy task beat a random policy."""

import pytest

from tcwm_rl.loops import find_checkpoint
from tcwm_rl.recipes import tdmpc
from tcwm_rl.recipes.config import compose_config

SHORT_RUN = [
    "env=Pendulum-v1",
    "steps=2000",  # agent steps: 4000 physics steps
    "seed=3",
    "progress=false",
    "batch_size=128",
    "planner.num_samples=128",
    "planner.num_elites=16",
    "planner.iterations=3",
    "planner.num_policy_samples=8",
    "train.seed_steps=500",
    "train.pretrain_updates=300",
    "train.eval_every=100000",
    "train.eval_episodes=2",
    "train.checkpoint_every=100000",
    "train.video_episodes=0",
    "num_threads=1",
]


# method=tdmpc at the same budget: its schedules shortened to the run, an episode per batch
TDMPC_SHORT_RUN = [
    *SHORT_RUN,
    "method=tdmpc",
    "action_repeat=2",
    "planner.num_samples=136",
    "planner.num_policy_samples=8",
    "planner.horizon=3",
    "train.horizon=3",
    "planner_schedule.min_std.steps=2000",
    "planner_schedule.horizon.steps=1000",
]


@pytest.mark.slow
@pytest.mark.parametrize("overrides", [SHORT_RUN, TDMPC_SHORT_RUN], ids=["tdmpc2", "tdmpc"])
def test_short_run_beats_random_and_writes_its_outputs(overrides, tmp_path, capsys):
    cfg = compose_config(tdmpc.CONFIG_DIR, overrides=[*overrides, f"output_dir={tmp_path}"])
    evals = tdmpc.run(cfg)
    random_return = float(
        (tmp_path / "logs" / "scalars" / "random" / "return.csv").read_text().split(",")[1]
    )
    assert evals[-1]["agent_steps"] == 2000 and evals[-1]["env_steps"] == 4000
    assert evals[-1]["return"] > random_return + 300, (evals, random_return)
    for name in ("config.yaml", "learning_curve.png"):
        assert (tmp_path / name).is_file(), name
    assert find_checkpoint(tmp_path).is_dir()
    assert "random policy" in capsys.readouterr().out
