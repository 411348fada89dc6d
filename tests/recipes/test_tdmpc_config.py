import pytest

from tcwm_rl.recipes import tdmpc
from tcwm_rl.recipes.config import ConfigError, compose_config

CONFIG_DIR = tdmpc.CONFIG_DIR


def test_default_config_is_cpu_scale():
    cfg = compose_config(CONFIG_DIR)
    assert cfg.model.name == "cpu" and cfg.env == "dmc/cartpole-swingup" and cfg.obs == "state"


@pytest.mark.parametrize(
    "size,latent,samples", [("1M", 128, 512), ("5M", 512, 512), ("19M", 768, 512)]
)
def test_paper_sizes_are_one_switch_away(size, latent, samples):
    cfg = compose_config(CONFIG_DIR, overrides=[f"model={size}"])
    assert cfg.model.latent_dim == latent and cfg.planner.num_samples == samples
    assert cfg.planner.iterations == 6 and cfg.planner.num_elites == 64


def test_unknown_key_names_it_and_lists_valid_keys():
    with pytest.raises(ConfigError, match=r"(?s)planer.*Valid keys: .*planner"):
        compose_config(CONFIG_DIR, overrides=["planer.num_samples=3"])


def test_unknown_model_size_lists_the_sizes():
    with pytest.raises(ConfigError, match=r"(?s)model.*7M.*5M"):
        compose_config(CONFIG_DIR, overrides=["model=7M"])


@pytest.mark.parametrize(
    "override,message",
    [
        ("env=dmc/cartpole-swingupp", "swingupp"),
        ("env=foo/bar", "foo"),
        ("obs=depth", "depth"),
        ("device=tpu", "tpu"),
    ],
)
def test_bad_values_fail_at_start_and_name_the_value(override, message, tmp_path):
    cfg = compose_config(CONFIG_DIR, overrides=[override, f"output_dir={tmp_path}"])
    with pytest.raises(ValueError, match=message):
        tdmpc.build(cfg)


def test_resume_without_checkpoint_is_a_clear_error(tmp_path):
    cfg = compose_config(CONFIG_DIR, overrides=["resume=true", f"output_dir={tmp_path / 'run'}"])
    with pytest.raises(FileNotFoundError, match="resume=true but .* holds no checkpoint"):
        tdmpc.run(cfg)
    assert not (tmp_path / "run").exists()


def test_torchrl_trainer_configs_in_the_same_process_do_not_shadow_our_keys():
    import torchrl.trainers.algorithms.configs  # noqa: F401  (registers env/model/... groups)

    cfg = compose_config(CONFIG_DIR, overrides=["env=dmc/reacher-easy", "model=1M"])
    assert cfg.env == "dmc/reacher-easy" and cfg.model.name == "1M"


def test_discount_heuristic_matches_tdmpc2():
    assert tdmpc.tdmpc_discount(500) == pytest.approx(0.99)
    assert tdmpc.tdmpc_discount(10) == 0.95 and tdmpc.tdmpc_discount(10_000) == 0.995


@pytest.mark.parametrize(
    "overrides, obs_shape, coef",
    [
        ([], (5,), 20.0),  # TD-MPC2's weight for state
        (["obs=pixels"], (9, 64, 64), 2.0),  # TD-MPC1's for pixels
        (["obs=pixels", "loss.consistency_coef=20"], (9, 64, 64), 20.0),  # a set value wins
    ],
)
def test_consistency_coef_auto_depends_on_the_observation(overrides, obs_shape, coef):
    small = ["model.latent_dim=16", "model.enc_dim=16", "model.mlp_dim=16", "model.num_channels=4"]
    cfg = compose_config(CONFIG_DIR, overrides=[*overrides, *small])
    updater = tdmpc.build_updater(cfg, obs_shape, action_dim=1, discount=0.99)
    assert updater.loss.consistency_coef == coef
