import pytest

from tcwm_rl.recipes import tdmpc, tdmpc_settings
from tcwm_rl.recipes.config import ConfigError, compose_config

CONFIG_DIR = tdmpc.CONFIG_DIR


def test_default_config_is_cpu_scale():
    cfg = compose_config(CONFIG_DIR)
    assert cfg.model.name == "cpu" and cfg.env == "dmc/cartpole-swingup" and cfg.obs == "state"


# tdmpc2/common/__init__.py: MODEL_SIZE (num_q 5 unless given)
PAPER_SIZES = {
    "1M": (128, 256, 384, 2, 2),
    "5M": (512, 256, 512, 2, 5),
    "19M": (768, 1024, 1024, 3, 5),
    "48M": (768, 1792, 1792, 4, 5),
    "317M": (1376, 4096, 4096, 5, 8),
}


@pytest.mark.parametrize("size", list(PAPER_SIZES))
def test_paper_sizes_are_the_reference(size):
    cfg = compose_config(CONFIG_DIR, overrides=[f"model={size}"])
    m = cfg.model
    widths = (m.latent_dim, m.enc_dim, m.mlp_dim, m.num_enc_layers, m.num_q)
    assert widths == PAPER_SIZES[size] and m.q_dropout == 0.01
    assert tdmpc_settings.reference_deviations(cfg) == []
    assert cfg.planner.eval_action == "sample" and cfg.train.eval_episodes == 10


def test_a_deviation_at_a_paper_size_logs_one_line(caplog):
    cfg = compose_config(CONFIG_DIR, overrides=["model=5M", "planner.eval_action=best"])
    assert tdmpc_settings.reference_deviations(cfg) == [
        "planner.eval_action=best (reference sample)"
    ]
    with caplog.at_level("WARNING"):
        tdmpc_settings.warn_if_not_reference(cfg)
    (record,) = caplog.records
    assert "model=5M" in record.message and "not the reference" in record.message
    caplog.clear()
    with caplog.at_level("WARNING"):  # the cpu size's deviations are its documented options
        tdmpc_settings.warn_if_not_reference(compose_config(CONFIG_DIR))
    assert not caplog.records
    assert "planner.num_samples=256 (reference 512)" in tdmpc_settings.reference_deviations(
        compose_config(CONFIG_DIR)
    )


def test_large_action_spaces_plan_two_more_iterations():
    cfg = compose_config(CONFIG_DIR, overrides=["model=5M"])
    assert tdmpc.planner_iterations(cfg, 19) == 6 and tdmpc.planner_iterations(cfg, 21) == 8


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
        (["obs=pixels"], (9, 64, 64), 2.0),  # model=cpu: TD-MPC1's for pixels
        (["obs=pixels", "loss.consistency_coef=20"], (9, 64, 64), 20.0),  # a set value wins
        (["obs=pixels", "model=5M"], (9, 64, 64), 20.0),  # paper sizes: TD-MPC2's
    ],
)
def test_consistency_coef_auto_depends_on_the_observation(overrides, obs_shape, coef):
    small = ["model.latent_dim=16", "model.enc_dim=16", "model.mlp_dim=16", "model.num_channels=4"]
    cfg = compose_config(CONFIG_DIR, overrides=[*overrides, *small])
    updater = tdmpc.build_updater(cfg, obs_shape, action_dim=1, discount=0.99)
    assert updater.loss.consistency_coef == coef


@pytest.mark.parametrize(
    "size,options",
    [
        ("cpu", (4, False, "orthogonal")),  # model/cpu.yaml's deviations
        ("5M", (3, True, "default")),  # TD-MPC2's (common/layers.py: conv, ShiftAug)
        ("19M", (3, True, "default")),
    ],
)
def test_each_size_names_its_pixel_encoder_options(size, options):
    import torch

    from tcwm_rl.modules import ConvEncoder
    from tcwm_rl.recipes.config import build_parts

    cfg = compose_config(CONFIG_DIR, overrides=[f"model={size}", "obs=pixels"])
    m = cfg.model
    assert (m.shift_pad, m.shift_in_eval, m.conv_init) == options
    args = {"encoder": {"obs_shape": [9, 64, 64], "size": tdmpc.tdmpc_model_size(cfg)}}
    encoder = build_parts({"encoder": m.parts.encoder}, args)["encoder"]
    assert isinstance(encoder, ConvEncoder)
    assert (encoder.augment.pad, encoder.augment.in_eval, encoder.conv_init) == options
    # a projection only where the latent is not the conv output (512): 5M is TD-MPC2's encoder
    assert (size == "5M") == isinstance(encoder.project, torch.nn.Identity)
