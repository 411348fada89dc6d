"""End to end: a short TD-MPC2 run on an easy task beats a random policy."""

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


@pytest.mark.slow
def test_short_run_beats_random_and_writes_its_outputs(tmp_path, capsys):
    cfg = compose_config(tdmpc.CONFIG_DIR, overrides=[*SHORT_RUN, f"output_dir={tmp_path}"])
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
