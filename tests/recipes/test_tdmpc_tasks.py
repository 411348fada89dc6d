"""method=tdmpc takes TD-MPC's per-task files and method=tdmpc_pixels its pixel file
(nicklashansen/tdmpc f4d85ec cfgs/tasks/*.yaml, cfgs/pixels.yaml), merged as its parse_cfg
does: default.yaml, then pixels.yaml (modality=pixels), then the domain's task file, then the
command line. TD-MPC2 has no per-task values."""

import pytest
import torch
from omegaconf import OmegaConf

from tcwm_rl.recipes import tdmpc, tdmpc_settings
from tcwm_rl.recipes.config import ConfigError, compose_config

CONFIG_DIR = tdmpc.CONFIG_DIR

# the reference's task files, as written there (train_steps: "<env steps>/${action_repeat}")
TASK_FILES = {
    "cfgs/tasks/default.yaml": {"action_repeat": 4},
    "cfgs/tasks/cartpole.yaml": {"action_repeat": 8},
    "cfgs/tasks/finger.yaml": {"action_repeat": 2},
    "cfgs/tasks/walker.yaml": {"action_repeat": 2},
    "cfgs/tasks/dog.yaml": {
        "train_steps": "5000000/${action_repeat}",
        "action_repeat": 2,
        "iterations": 8,
        "latent_dim": 100,
        "batch_size": 2048,
        "lr": 3e-4,
    },
    "cfgs/tasks/humanoid.yaml": {
        "train_steps": "3000000/${action_repeat}",
        "action_repeat": 2,
        "iterations": 12,
        "latent_dim": 100,
    },
}
# cfgs/default.yaml's values of the same keys, and pixels.yaml's over them
DEFAULT_YAML = {
    "train_steps": "500000/${action_repeat}",
    "iterations": 6,
    "latent_dim": 50,
    "batch_size": 512,
    "lr": 1e-3,
}
PIXELS_YAML = {
    "train_steps": "3000000/${action_repeat}",
    "frame_stack": 3,
    "num_channels": 32,
    "img_size": 84,
    "lr": 3e-4,
    "batch_size": 256,
}
# the reference's key -> this recipe's (train_steps: agent steps, as the reference counts them)
RECIPE_KEYS = {
    "action_repeat": "action_repeat",
    "train_steps": "steps",
    "iterations": "planner.iterations",
    "latent_dim": "model.latent_dim",
    "batch_size": "batch_size",
    "lr": "optim.lr",
    "frame_stack": "frame_stack",
    "num_channels": "model.num_channels",
    "img_size": "image_size",
}
# a task of each file: (env, its file)
TASKS = [
    ("dmc/quadruped-run", "cfgs/tasks/default.yaml"),
    ("dmc/cartpole-swingup_sparse", "cfgs/tasks/cartpole.yaml"),
    ("dmc/finger-turn_hard", "cfgs/tasks/finger.yaml"),
    ("dmc/walker-run", "cfgs/tasks/walker.yaml"),
    ("dmc/dog-run", "cfgs/tasks/dog.yaml"),
    ("dmc/humanoid-walk", "cfgs/tasks/humanoid.yaml"),
]


def reference_cfg(task_file: str, pixels: bool) -> dict:
    """The reference's parse_cfg merge for a task file: recipe key -> value."""
    merged = {**DEFAULT_YAML, **(PIXELS_YAML if pixels else {}), **TASK_FILES[task_file]}
    repeat = merged["action_repeat"]
    numerator, _ = merged.pop("train_steps").split("/")
    out = {RECIPE_KEYS[k]: v for k, v in merged.items()}
    out["steps"] = int(numerator) // repeat
    return out


def resolved(cfg, key):
    """``key``'s value in ``cfg`` (``action_repeat``: its ``auto`` resolved)."""
    if key == "action_repeat":
        return tdmpc_settings.resolve_action_repeat(cfg)
    return OmegaConf.select(cfg, key)


def test_the_task_table_is_the_reference_task_files():
    table = {f"cfgs/tasks/{d}.yaml": v for d, v in tdmpc_settings.TDMPC_TASKS.items()}
    assert set(table) == set(TASK_FILES)
    for name, values in TASK_FILES.items():
        expected = {k: int(v.split("/")[0]) if k == "train_steps" else v for k, v in values.items()}
        assert table[name] == expected, name


@pytest.mark.parametrize("pixels", [False, True], ids=["state", "pixels"])
@pytest.mark.parametrize("env, task_file", TASKS)
def test_method_tdmpc_takes_the_task_files_values(env, task_file, pixels):
    method = "tdmpc_pixels" if pixels else "tdmpc"
    cfg = compose_config(CONFIG_DIR, overrides=[f"method={method}", f"env={env}"])
    for key, value in reference_cfg(task_file, pixels).items():
        assert resolved(cfg, key) == value, f"{key} of {env} ({method}) is not {task_file}'s"
    assert cfg.obs == ("pixels" if pixels else "state") and cfg.method.name == "tdmpc"
    assert tdmpc_settings.reference_deviations(cfg) == []  # the task's reference


def test_explicit_overrides_win_over_the_task_file():
    overrides = [
        "method=tdmpc",
        "env=dmc/dog-run",
        "planner.iterations=3",
        "model.latent_dim=32",
        "batch_size=64",
        "optim.lr=1e-3",
        "steps=1000",
        "action_repeat=4",
    ]
    cfg = compose_config(CONFIG_DIR, overrides=overrides)
    assert (cfg.planner.iterations, cfg.model.latent_dim, cfg.batch_size) == (3, 32, 64)
    assert (cfg.optim.lr, cfg.steps, tdmpc_settings.resolve_action_repeat(cfg)) == (1e-3, 1000, 4)
    # each named against dog's reference, not default.yaml's
    deviations = tdmpc_settings.reference_deviations(cfg)
    for key, ref in [("planner.iterations", 8), ("model.latent_dim", 100), ("batch_size", 2048)]:
        assert any(d.startswith(f"{key}=") and f"(reference {ref})" in d for d in deviations)
    # the action repeat divides the reference's train_steps when steps is not given
    repeat4 = compose_config(
        CONFIG_DIR, overrides=["method=tdmpc", "env=dmc/dog-run", "action_repeat=4"]
    )
    assert repeat4.steps == 5_000_000 // 4
    # env_steps= still sets the agent steps over steps
    env_steps = compose_config(
        CONFIG_DIR, overrides=["method=tdmpc", "env=dmc/dog-run", "env_steps=1000"]
    )
    assert tdmpc_settings.agent_steps(env_steps, 2) == 500


def test_a_saved_config_holds_the_tasks_numbers():
    cfg = compose_config(CONFIG_DIR, overrides=["method=tdmpc_pixels", "env=dmc/dog-run"])
    saved = OmegaConf.create(OmegaConf.to_yaml(cfg, resolve=True))  # as run() writes it
    assert (saved.planner.iterations, saved.model.latent_dim, saved.batch_size) == (8, 100, 2048)
    assert (saved.optim.lr, saved.steps, saved.image_size) == (3e-4, 2_500_000, 84)


def test_outside_dm_control_the_default_files_values_and_a_named_action_repeat():
    cfg = compose_config(
        CONFIG_DIR, overrides=["method=tdmpc", "env=Pendulum-v1", "action_repeat=2"]
    )
    values = (cfg.planner.iterations, cfg.model.latent_dim, cfg.batch_size, cfg.steps)
    assert values == (6, 50, 512, 500_000 // 2)  # default.yaml's, train_steps over the repeat
    with pytest.raises(ConfigError, match="tdmpc_task: 'latent' is not a TD-MPC task-file key"):
        tdmpc_settings.tdmpc_task_value("dmc/dog-run", "latent", 1)
    with pytest.raises(ConfigError, match="action_repeat=auto.*Pendulum-v1"):
        tdmpc_settings.tdmpc_steps("Pendulum-v1", "auto", 500_000)


@pytest.mark.parametrize("model", ["cpu", "5M"])
def test_tdmpc2_has_no_per_task_values(model):
    def plain(env):
        cfg = OmegaConf.to_container(
            compose_config(CONFIG_DIR, overrides=[f"model={model}", f"env={env}"]), resolve=True
        )
        return {k: v for k, v in cfg.items() if k not in ("env", "output_dir")}

    assert plain("dmc/dog-run") == plain("dmc/cartpole-swingup") == plain("dmc/humanoid-walk")
    paper = compose_config(CONFIG_DIR, overrides=["model=5M", "env=dmc/dog-run"])
    assert tdmpc_settings.reference_deviations(paper) == []


# a pixel method=tdmpc run at a tiny scale: 10 random steps, 2 pretraining updates, then one
# update per step (10 agent steps per episode at action_repeat 100)
TINY_PIXELS = [
    "method=tdmpc_pixels",
    "env=dmc/cartpole-swingup",
    "action_repeat=100",
    "image_size=40",
    "model.shift_pad=1",
    "model.num_channels=4",
    "model.latent_dim=8",
    "model.mlp_dim=16",
    "batch_size=4",
    "planner.num_samples=8",
    "planner.num_elites=2",
    "planner.num_policy_samples=2",
    "planner.iterations=1",
    "planner.horizon=2",
    "train.horizon=2",
    "steps=14",
    "train.seed_steps=10",
    "train.pretrain_updates=2",
    "train.frames_per_batch=2",
    "train.eval_every=1000",
    "train.eval_episodes=1",
    "train.checkpoint_every=1000",
    "train.video_episodes=0",
    "progress=false",
    "num_threads=1",
]


class RecordingShift(torch.nn.Module):
    """The encoder's shift, recording each call's mode and whether it moved the frames."""

    def __init__(self, shift: torch.nn.Module) -> None:
        super().__init__()
        self.shift, self.calls = shift, []

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        self.shift.train(self.training)
        out = self.shift(x)
        self.calls.append((self.training, not torch.equal(out, x)))
        return out


def test_a_tiny_pixel_tdmpc_run_updates_its_pixel_encoder(tmp_path):
    cfg = compose_config(CONFIG_DIR, overrides=[*TINY_PIXELS, f"output_dir={tmp_path}"])
    loop = tdmpc.build(cfg)
    loss = loop.updater.loss
    encoder = loss.world_model.encoder
    assert encoder.in_keys == ["pixels"] and type(encoder.module).__name__ == "TOLDPixelEncoder"
    assert loop.env.observation_spec["pixels"].shape == (9, 40, 40)
    encoder.module.augment = RecordingShift(encoder.module.augment)
    before = {k: v.detach().clone() for k, v in encoder.module.state_dict().items()}
    target = [t.detach().clone() for t in loss.target_encoder_params.values(True, True)]
    loop.run()
    assert loop.state.pretrain_done == 2 and loop.state.agent_steps == 14
    moved = [k for k, v in encoder.module.state_dict().items() if not torch.equal(v, before[k])]
    assert set(moved) == set(before)  # every conv and the Linear were trained
    now = loss.target_encoder_params.values(True, True)
    assert any(not torch.equal(a, b) for a, b in zip(now, target, strict=True))  # the EMA target
    calls = encoder.module.augment.calls
    # updates (training mode) shift obs and next obs; planning (eval mode) never shifts
    assert any(training and moved for training, moved in calls)
    assert any(not training for training, _ in calls)
    assert not any(moved for training, moved in calls if not training)
