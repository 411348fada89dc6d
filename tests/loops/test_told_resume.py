"""A tiny method=tdmpc (TD-MPC) run stopped and resumed continues as an uninterrupted one: its
loop counters, prioritised buffer, EMA target encoder and planner schedules."""

import pytest
import torch

from tcwm_rl.recipes import tdmpc
from tcwm_rl.recipes.config import compose_config

CONFIG_DIR = tdmpc.CONFIG_DIR


# a tiny method=tdmpc run: 40 random steps, then updates; schedules over 96 agent steps
TINY_TDMPC = [
    "method=tdmpc",
    "action_repeat=2",
    "planner.num_samples=24",
    "planner.num_policy_samples=4",
    "planner.num_elites=4",
    "planner.iterations=2",
    "planner.horizon=3",
    "train.horizon=3",
    "planner_schedule.min_std.steps=96",
    "planner_schedule.horizon.steps=96",
    "train.frames_per_batch=4",
    "train.seed_steps=40",
    "train.pretrain_updates=4",
    "train.eval_every=48",
    "train.checkpoint_every=48",
    "model.latent_dim=8",
    "model.enc_dim=16",
    "model.mlp_dim=16",
]


def test_a_tiny_tdmpc_run_resumes_its_priorities_targets_and_schedules(
    tmp_path, tdmpc_tiny, loop_counters
):
    def config(out, *extra):
        overrides = [*tdmpc_tiny, *TINY_TDMPC, *extra, f"output_dir={out}"]
        return compose_config(CONFIG_DIR, overrides=overrides)

    whole = tdmpc.build(config(tmp_path / "whole", "steps=96"))
    whole.run()
    tdmpc.run(config(tmp_path / "half", "steps=48"))
    resumed = tdmpc.build(config(tmp_path / "half", "steps=96", "resume=true"))
    resumed.run(resume=True)
    assert loop_counters(resumed) == loop_counters(whole)
    for loop in (whole, resumed):  # the schedules' ends: horizon 3, std floor 0.05
        assert loop.policy.config.horizon == 3
        assert loop.policy.config.min_std == pytest.approx(0.05)
    loss = resumed.updater.loss
    online = loss.encoder_params.detach()
    moved = [float((t - o).abs().max()) for t, o in zip(
        loss.target_encoder_params.values(True, True), online.values(True, True), strict=True
    )]  # fmt: skip
    assert max(moved) > 0  # an EMA target, not the online encoder
    sampler = resumed.buffer.sampler
    held = sampler._sum_tree[torch.arange(len(resumed.buffer))]
    assert torch.as_tensor(held).std() > 0  # the TD errors set the priorities
