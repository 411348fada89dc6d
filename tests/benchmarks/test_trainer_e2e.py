"""benchmarks/trainer_e2e.py: our side's command is a valid ``model=1M`` config with the
compared settings, and the table sets each side against torchrl's run of the same settings."""

import argparse

from benchmarks import trainer_e2e
from tcwm_rl.recipes import tdmpc
from tcwm_rl.recipes.config import compose_config
from tcwm_rl.recipes.validation import validate_config


def test_our_command_is_the_1m_config_with_the_compared_settings(tmp_path):
    args = argparse.Namespace(steps=1000, seed_steps=500, threads=2, seed=1)
    command = trainer_e2e.ours_command(args, tmp_path)
    assert command[1:4] == ["-m", "tcwm_rl", "tdmpc"]
    cfg = compose_config(tdmpc.CONFIG_DIR, overrides=command[4:])
    validate_config(cfg, "tdmpc")
    assert (cfg.model.name, cfg.batch_size, cfg.planner.horizon) == ("1M", 256, 3)
    assert (cfg.planner.num_samples, cfg.planner.num_elites, cfg.planner.iterations) == (512, 64, 6)
    assert cfg.planner.num_policy_samples == 24 and cfg.train.updates_per_step == 1.0
    assert cfg.train.pretrain_updates == cfg.train.seed_steps == 500
    assert cfg.train.frames_per_batch == trainer_e2e.FRAMES_PER_BATCH


def test_the_table_compares_each_side_with_torchrls_run_of_the_same_settings():
    common = {"env": trainer_e2e.ENV, "model": "1M", "threads": 2, "wall_s": 1.0}
    rows = [
        {**common, "side": "torchrl", "steps": 1000, "seed_steps": 500, "env_steps_per_s": 4.0},
        {**common, "side": "ours", "steps": 1000, "seed_steps": 500, "env_steps_per_s": 9.0},
        {**common, "side": "ours", "steps": 2000, "seed_steps": 500, "env_steps_per_s": 9.0},
    ]
    lines = trainer_e2e.table(rows).splitlines()
    assert "| 1.00x |" in lines[2] and "| 2.25x |" in lines[3] and "| - |" in lines[4]
