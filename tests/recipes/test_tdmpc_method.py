"""method=tdmpc is TD-MPC's reference config (nicklashansen/tdmpc f4d85ec), one switch from
TD-MPC2's default."""

import pytest
from omegaconf import OmegaConf

from tcwm_rl.recipes import tdmpc, tdmpc_settings
from tcwm_rl.recipes.config import ConfigError, compose_config
from tcwm_rl.recipes.validation import validate_config

CONFIG_DIR = tdmpc.CONFIG_DIR

# recipe key -> (the reference's value, where it is: cfgs/default.yaml line, or src/ file: line)
TDMPC_SOURCE = {
    "loss.discount": (0.99, "cfgs/default.yaml:5 discount"),
    "planner.iterations": (6, "cfgs/default.yaml:10 iterations"),
    "planner.num_samples": (512 + 25, "cfgs/default.yaml:11,13 num_samples + mixture_coef x 512"),
    "planner.num_policy_samples": (25, "cfgs/default.yaml:13 int(mixture_coef 0.05 x 512)"),
    "planner.num_elites": (64, "cfgs/default.yaml:12 num_elites"),
    "model.parts.policy.noise_std": (0.05, "cfgs/default.yaml:14 min_std (pi(z, min_std))"),
    "planner.min_std": (0.05, "cfgs/default.yaml:14,28 min_std, the end of std_schedule"),
    "planner.temperature": (0.5, "cfgs/default.yaml:15 temperature"),
    "planner.momentum": (0.1, "cfgs/default.yaml:16 momentum"),
    "batch_size": (512, "cfgs/default.yaml:19 batch_size"),
    "train.horizon": (5, "cfgs/default.yaml:21 horizon"),
    "planner.horizon": (5, "cfgs/default.yaml:21,29 horizon, the end of horizon_schedule"),
    "loss.reward_coef": (0.5, "cfgs/default.yaml:22 reward_coef"),
    "loss.value_coef": (0.1, "cfgs/default.yaml:23 value_coef"),
    "loss.consistency_coef": (2, "cfgs/default.yaml:24 consistency_coef"),
    "loss.rho": (0.5, "cfgs/default.yaml:25 rho"),
    "optim.lr": (1e-3, "cfgs/default.yaml:27 lr"),
    "planner_schedule.min_std": (
        {"start": 0.5, "end": 0.05, "steps": 25000},
        "cfgs/default.yaml:28 linear(0.5, min_std, 25000)",
    ),
    "planner_schedule.horizon": (
        {"start": 1, "end": 5, "steps": 25000},
        "cfgs/default.yaml:29 linear(1, horizon, 25000)",
    ),
    "replay.alpha": (0.6, "cfgs/default.yaml:30 per_alpha"),
    "replay.beta": (0.4, "cfgs/default.yaml:31 per_beta"),
    "optim.grad_clip": (10, "cfgs/default.yaml:32 grad_clip_norm"),
    "train.seed_steps": (5000, "cfgs/default.yaml:33 seed_steps"),
    "train.pretrain_updates": (5000, "src/train.py:60 num_updates = seed_steps"),
    "optim.target_update_every": (2, "cfgs/default.yaml:34 update_freq"),
    "optim.tau": (0.01, "cfgs/default.yaml:35 tau"),
    "model.enc_dim": (256, "cfgs/default.yaml:38 enc_dim"),
    "model.mlp_dim": (512, "cfgs/default.yaml:39 mlp_dim"),
    "model.latent_dim": (50, "cfgs/default.yaml:40 latent_dim"),
    "train.eval_episodes": (10, "cfgs/default.yaml:50 eval_episodes"),
    "method.eval_every_env_steps": (20000, "cfgs/default.yaml:49 eval_freq (env steps)"),
    "model.num_q": (2, "src/algorithm/tdmpc.py:18 _Q1, _Q2"),
    "model.num_bins": (0, "src/algorithm/tdmpc.py:203-205 scalar mse reward and Q"),
    "loss.loss_clamp": (1e4, "src/algorithm/tdmpc.py:210-212 .clamp(max=1e4)"),
    "loss.value_member_reduction": ("sum", "src/algorithm/tdmpc.py:205 mse(Q1,.) + mse(Q2,.)"),
    "loss.target_encoder": (True, "src/algorithm/tdmpc.py:196 model_target.h(next_obs)"),
    "loss.entropy_coef": (0, "src/algorithm/tdmpc.py:161-163 pi_loss = -Q"),
    "loss.q_scale": (False, "src/algorithm/tdmpc.py:163 -Q.mean(), no scale"),
    "loss.policy_q": ("min", "src/algorithm/tdmpc.py:162 torch.min(*Q(z, a))"),
    "loss.policy_horizon_reduction": ("sum", "src/algorithm/tdmpc.py:163 pi_loss += ..."),
    "cost.q_reduction": ("min", "src/algorithm/tdmpc.py:88 torch.min(*Q(z, pi(z)))"),
    "optim.enc_lr_scale": (1.0, "src/algorithm/tdmpc.py:59 one Adam over model.parameters()"),
    "optim.policy_eps": (1e-8, "src/algorithm/tdmpc.py:60 Adam's default eps"),
    "planner.max_std": (2, "src/algorithm/tdmpc.py:118,140 std = 2; clamp_(std, 2)"),
    "planner.eval_action": ("sample", "src/algorithm/tdmpc.py:145 np.random.choice(p=score)"),
    "planner.nan_cost": (0, "src/algorithm/tdmpc.py:128 nan_to_num_(0)"),
    "replay.prioritized": (True, "src/algorithm/helper.py:ReplayBuffer (PER)"),
    "train.frames_per_batch": ("episode", "src/train.py:49-61 collect an episode, then update"),
    "train.updates_per_step": (1, "src/train.py:60 num_updates = episode_length"),
}


def _value(cfg, key):
    value = OmegaConf.select(cfg, key)
    return OmegaConf.to_container(value) if OmegaConf.is_config(value) else value


@pytest.mark.parametrize("key", list(TDMPC_SOURCE))
def test_method_tdmpc_is_the_reference_config(key):
    cfg = compose_config(CONFIG_DIR, overrides=["method=tdmpc"])
    reference, source = TDMPC_SOURCE[key]
    assert _value(cfg, key) == reference, f"{key} differs from the reference's {source}"


def test_method_tdmpc_has_no_deviation_and_its_table_agrees_with_the_sources():
    cfg = compose_config(CONFIG_DIR, overrides=["method=tdmpc"])
    assert cfg.model.name == "told" and tdmpc_settings.reference_deviations(cfg) == []
    for key, (reference, _) in TDMPC_SOURCE.items():
        if key in tdmpc_settings.TDMPC_REFERENCE:
            assert tdmpc_settings.TDMPC_REFERENCE[key] == reference, key


def test_a_tdmpc_deviation_logs_one_line(caplog):
    cfg = compose_config(CONFIG_DIR, overrides=["method=tdmpc", "planner.momentum=0"])
    with caplog.at_level("WARNING"):
        tdmpc_settings.warn_if_not_reference(cfg)
    (record,) = caplog.records
    assert "TD-MPC reference" in record.message and "planner.momentum=0" in record.message


def test_tdmpc2_stays_the_default_and_unchanged():
    cfg = compose_config(CONFIG_DIR)
    assert cfg.method.name == "tdmpc2" and cfg.model.name == "cpu"
    paper = compose_config(CONFIG_DIR, overrides=["model=5M", "method=tdmpc2"])
    assert tdmpc_settings.reference_deviations(paper) == []


@pytest.mark.parametrize(
    "env, repeat",
    [
        ("dmc/cartpole-swingup", 8),  # cfgs/tasks/cartpole.yaml
        ("dmc/walker-walk", 2),  # cfgs/tasks/walker.yaml
        ("dmc/finger-spin", 2),  # cfgs/tasks/finger.yaml
        ("dmc/reacher-easy", 4),  # cfgs/tasks/default.yaml
        ("dmc/cheetah-run", 4),
    ],
)
def test_action_repeat_auto_is_the_reference_per_task(env, repeat):
    cfg = compose_config(CONFIG_DIR, overrides=["method=tdmpc", f"env={env}"])
    assert tdmpc_settings.resolve_action_repeat(cfg) == repeat


def test_action_repeat_auto_outside_dm_control_is_a_named_error():
    cfg = compose_config(CONFIG_DIR, overrides=["method=tdmpc", "env=mw/reach-v3"])
    with pytest.raises(ConfigError, match="action_repeat=auto.*mw/reach-v3"):
        tdmpc_settings.resolve_action_repeat(cfg)


def test_env_steps_count_the_reference_unit():
    cfg = compose_config(CONFIG_DIR, overrides=["method=tdmpc", "env_steps=100000"])
    assert tdmpc_settings.agent_steps(cfg, 8) == 12_500  # cartpole: 100k env steps
    assert tdmpc_settings.eval_every(cfg, 12_500, 8) == 2_500  # eval_freq 20000 env steps
    assert tdmpc_settings.agent_steps(compose_config(CONFIG_DIR), 2) == 100_000
    with pytest.raises(ConfigError, match="env_steps=100001 is not a multiple"):
        bad = compose_config(CONFIG_DIR, overrides=["env_steps=100001"])
        tdmpc_settings.agent_steps(bad, 8)


def test_frames_per_batch_episode_is_one_episode():
    cfg = compose_config(CONFIG_DIR, overrides=["method=tdmpc"])
    assert tdmpc_settings.frames_per_batch(cfg, 125) == 125
    assert tdmpc_settings.frames_per_batch(compose_config(CONFIG_DIR), 125) == 4


@pytest.mark.parametrize(
    "override, message",
    [
        ("method=tdmpc3", "tdmpc3"),
        ("loss.policy_q=max", "policy_q"),
        ("planner.momentum=1.5", "planner.momentum"),
        ("model.num_bins=1", "model.num_bins"),
        ("planner_schedule.min_std=0.3", "planner_schedule.min_std"),
    ],
)
def test_bad_method_settings_are_named(override, message):
    with pytest.raises(ConfigError, match=message):
        validate_config(compose_config(CONFIG_DIR, overrides=[override]), "tdmpc")


def test_planner_policy_acts_from_the_policy_prior_in_training_too(tmp_path, tdmpc_tiny):
    from tcwm_rl.planners import PolicyPriorActor

    overrides = [*tdmpc_tiny, "planner=policy", "steps=200", f"output_dir={tmp_path}"]
    cfg = compose_config(CONFIG_DIR, overrides=overrides)
    loop = tdmpc.build(cfg)
    assert isinstance(loop.policy, PolicyPriorActor) and loop.step_hooks == ()
    evals = tdmpc.run(cfg)
    assert evals[-1]["agent_steps"] == 200
    with pytest.raises(ConfigError, match="planner.mode"):
        validate_config(compose_config(CONFIG_DIR, overrides=["planner.mode=random"]), "tdmpc")
