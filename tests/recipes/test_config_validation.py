"""Every config key of every recipe has a type-and-range rule, checked at start: a bad value is a
named error (the key, the value, what is valid) before anything is written, and so is an output
folder that cannot be written.

Tests run as root here, and chmod does not stop root from writing: an unwritable folder is an
output_dir below a regular file, or ``os.access`` patched to refuse one folder."""

import itertools
import os
from pathlib import Path

import pytest

from tcwm_rl.recipes import collect, evaluate, lewm, tcwm, tdmpc
from tcwm_rl.recipes.config import (
    ConfigError,
    OutputFolderError,
    _groups,
    check_output_folder,
    compose_config,
    config_dir,
)
from tcwm_rl.recipes.validation import RULES, leaf_keys, recipe_rules, validate_config

NO_LOGGING = ["hydra/job_logging=none", "hydra/hydra_logging=none"]
MAINS = {"tdmpc": tdmpc.main, "lewm": lewm.main, "tcwm": tcwm.main, "collect": collect.main}


def group_jobs(recipe: str) -> list[list[str]]:
    """Every combination of the recipe's config groups (but ``env_model``, which ``env`` and
    ``model`` pick), then every option of every group alone."""
    groups = _groups(config_dir(recipe))
    chosen = [[f"{g}={o}" for o in options] for g, options in groups.items() if g != "env_model"]
    alone = [[f"{g}={o}"] for g, options in groups.items() for o in options]
    return [list(job) for job in itertools.product(*chosen)] + alone


@pytest.fixture(scope="module")
def configs() -> dict[str, list]:
    """recipe -> [(overrides, composed config)] over ``group_jobs``."""
    return {r: [(job, compose_config(r, overrides=job)) for job in group_jobs(r)] for r in RULES}


@pytest.mark.parametrize("recipe", sorted(RULES))
def test_every_key_of_every_config_has_a_rule_and_every_rule_a_key(configs, recipe):
    rules, _ = recipe_rules(recipe)
    seen = set()
    for job, cfg in configs[recipe]:
        keys = set(leaf_keys(cfg, rules))
        assert keys - set(rules) == set(), f"{recipe} {job}: keys without a rule"
        seen |= keys
    assert set(rules) - seen == set(), f"{recipe}: rules of keys no config has"
    assert not any("_target_" in k for k in seen)  # model.parts.*, cost, proposal: user code


@pytest.mark.parametrize("recipe", sorted(RULES))
def test_the_default_configs_and_every_group_option_validate(configs, recipe):
    for _, cfg in configs[recipe]:
        validate_config(cfg, recipe)
    validate_config(compose_config(recipe), recipe)


def test_a_new_key_without_a_rule_is_found():
    cfg = compose_config("tdmpc", overrides=["+train.new_key=3"])
    rules, _ = recipe_rules("tdmpc")
    assert set(leaf_keys(cfg, rules)) - set(rules) == {"train.new_key"}


# (override, what the message must say) per class of bad value; the key and the value are
# read off the override.
BAD_VALUES = {
    "tdmpc": [
        ("steps=abc", "an integer >= 1"),
        ("planner.horizon=abc", "an integer >= 1"),
        ("optim.lr=abc", "a number > 0"),
        ("steps=1e5", "an integer >= 1"),  # a float for a count
        ("train.checkpoint_every=0", "an integer >= 1"),
        ("train.log_every=0", "an integer >= 1"),
        ("train.keep_checkpoints=0", "an integer >= 1"),
        ("batch_size=0", "an integer >= 1"),
        ("train.eval_episodes=0", "an integer >= 1"),
        ("planner.num_samples=-4", "an integer >= 1"),
        ("optim.lr=0", "a number > 0"),
        ("optim.tau=1.5", "a number > 0 and <= 1"),
        ("model.q_dropout=1", "a number >= 0 and < 1"),
        ("train.seed_steps=many", "'auto' or an integer >= 1"),
        ("planner.schedule=mpi", "one of 'mppi', 'cem'"),
        ("obs=depth", "one of 'state', 'pixels'"),
        ("logger.backend=print", "one of 'csv', 'wandb'"),
        ("resume=maybe", "true or false"),
        ("seed=-1", "an integer >= 0"),
    ],
    "lewm": [
        ("train.steps=abc", "null or an integer >= 1"),
        ("planner.horizon=abc", "an integer >= 1"),
        ("optim.lr=abc", "a number > 0"),
        ("optim.lr=-1e-3", "a number > 0"),
        ("train.checkpoint_every=0", "an integer >= 1"),
        ("train.log_every=0", "an integer >= 1"),
        ("train.keep_checkpoints=0", "an integer >= 1"),
        ("batch_size=0", "an integer >= 1"),
        ("eval.episodes=0", "an integer >= 1"),
        ("dataset.holdout=1.5", "a number >= 0 and < 1"),
        ("train.warmup_fraction=1", "a number >= 0 and < 1"),
        ("train.lr_schedule=linear", "one of 'constant', 'cosine', 'warmup_cosine'"),
        ("train.precision=fp16", "one of 'fp32', 'bf16'"),
        ("train.epoch_unit=clips", "one of 'auto', 'env_steps', 'model_steps'"),
        ("eval.task_source=replay", "one of 'heldout', 'dataset'"),
        ("planner.schedule=mpi", "one of 'mppi', 'cem'"),
        ("device=tpu", "'auto', 'cpu', 'cuda' or 'cuda:N'"),
    ],
    "tcwm": [
        ("env=nowhere", "one of 'tworoom'"),  # a key here; a config group in lewm
        ("train.steps=abc", "null or an integer >= 1"),
        ("optim.lr=abc", "a number > 0"),
        ("optim.projection_lr=0", "null or a number > 0"),
        ("train.checkpoint_every=0", "an integer >= 1"),
        ("eval.episodes=0", "an integer >= 1"),
        ("loss.temperature=0", "a number > 0"),
        ("frozen.backend=clip", "one of 'efficientnet_lite0'"),
        ("model.projection=conv", "one of 'linear', 'random', 'mlp'"),
    ],
    "collect": [
        ("episodes=abc", "an integer >= 1"),
        ("episodes=0", "an integer >= 1"),
        ("frame_skip=0", "an integer >= 1"),
        ("hdf5.min_episode_steps=0", "an integer >= 1"),
        ("hdf5.resize=yes", "true or false"),
        ("env=nowhere", "one of 'tworoom'"),
    ],
}


@pytest.mark.parametrize(
    "recipe, override, valid", [(r, o, v) for r, cases in BAD_VALUES.items() for o, v in cases]
)
def test_a_bad_value_names_the_key_the_value_and_what_is_valid(recipe, override, valid):
    key = override.partition("=")[0]
    cfg = compose_config(recipe, overrides=[override])
    with pytest.raises(ConfigError) as err:
        validate_config(cfg, recipe)
    message = str(err.value)
    value = cfg
    for part in key.split("."):
        value = value[part]
    assert message.startswith(f"{key} must be {valid}") and f"got {value!r}." in message


@pytest.mark.parametrize(
    "recipe, overrides, message",
    [
        ("tdmpc", ["planner.num_elites=300"], "planner.num_elites=300 exceeds planner.num_samples"),
        ("tdmpc", ["planner.num_policy_samples=256"], "must be below planner.num_samples=256"),
        ("tdmpc", ["planner.min_std=3"], "planner.min_std=3 must be <= planner.max_std=2.0"),
        ("tdmpc", ["model.latent_dim=60"], "multiple of model.simnorm_group=8"),
        ("lewm", ["model=paper", "train.steps=10"], "exactly one of train.steps (10)"),
        ("lewm", ["eval.history=4"], "eval.history=4 exceeds the model's window"),
        ("lewm", ["eval.receding_horizon=6"], "eval.receding_horizon must be in [1, planner"),
        ("lewm", ["eval.receding_horizon=2", "planner.schedule=mppi"], "planner.schedule=cem"),
        ("tcwm", ["model.aligned_dim=65"], "model.aligned_dim=65 exceeds model.latent_dim=64"),
    ],
)
def test_values_that_conflict_are_named(recipe, overrides, message):
    with pytest.raises(ConfigError) as err:
        validate_config(compose_config(recipe, overrides=overrides), recipe)
    assert message in str(err.value)


def test_every_bad_key_is_named_at_once():
    cfg = compose_config("tdmpc", overrides=["steps=abc", "batch_size=0", "optim.lr=abc"])
    with pytest.raises(ConfigError) as err:
        validate_config(cfg, "tdmpc")
    assert all(k in str(err.value) for k in ("steps must", "batch_size must", "optim.lr must"))


def test_nullable_keys_take_null():
    cfg = compose_config("lewm", overrides=["model=paper"])  # train.steps=null, epochs=100
    assert cfg.train.steps is None and cfg.train.epochs == 100
    validate_config(cfg, "lewm")
    with pytest.raises(ConfigError, match=r"^eval.episodes must be an integer >= 1, got None"):
        validate_config(compose_config("lewm", overrides=["eval.episodes=null"]), "lewm")


@pytest.mark.parametrize(
    "recipe, override",
    [
        ("tdmpc", "steps=abc"),
        ("tdmpc", "train.eval_episodes=0"),
        ("lewm", "optim.lr=abc"),
        ("tcwm", "planner.horizon=abc"),
        ("collect", "episodes=0"),
    ],
)
def test_the_command_line_refuses_a_bad_value_and_writes_nothing(
    tmp_path, monkeypatch, capsys, recipe, override
):
    monkeypatch.chdir(tmp_path)
    with pytest.raises(SystemExit) as exit_info:
        MAINS[recipe]([override, *NO_LOGGING])
    assert exit_info.value.code == 2
    err = capsys.readouterr().err
    assert err.startswith(f"tcwm-{recipe}: {override.partition('=')[0]} must be")
    assert "Traceback" not in err
    assert list(tmp_path.iterdir()) == []  # no run folder, no dataset folder, no hydra record


def test_a_sweep_is_refused_before_its_first_job_writes(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    with pytest.raises(SystemExit) as exit_info:
        tdmpc.main(["-m", "seed=1,2", "train.eval_episodes=1,0", *NO_LOGGING])
    assert exit_info.value.code == 2
    assert "train.eval_episodes must be an integer >= 1, got 0." in capsys.readouterr().err
    assert list(tmp_path.iterdir()) == []


def test_a_run_started_from_python_is_checked_first(tmp_path):
    cfg = compose_config(
        "tdmpc", overrides=["train.eval_episodes=0", f"output_dir={tmp_path / 'r'}"]
    )
    with pytest.raises(ConfigError, match="train.eval_episodes must be an integer >= 1, got 0"):
        tdmpc.run(cfg)
    with pytest.raises(ConfigError, match="episode_steps must be an integer >= 1, got 0"):
        collect.run(
            compose_config("collect", overrides=["episode_steps=0", f"out={tmp_path / 'd'}"])
        )
    assert list(tmp_path.iterdir()) == []


# -- the output folder --------------------------------------------------------------------------


@pytest.mark.parametrize(
    "recipe, key", [("tdmpc", "output_dir"), ("lewm", "output_dir"), ("collect", "out")]
)
def test_an_output_folder_below_a_file_is_refused_at_start(
    tmp_path, monkeypatch, capsys, recipe, key
):
    monkeypatch.chdir(tmp_path)
    blocker = tmp_path / "a_file"
    blocker.write_text("x")
    with pytest.raises(SystemExit) as exit_info:
        MAINS[recipe]([f"{key}={blocker / 'run'}", *NO_LOGGING])
    assert exit_info.value.code == 2
    err = capsys.readouterr().err
    assert f"{key}={blocker / 'run'}: {blocker} is a file" in err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a_file"]
    assert blocker.read_text() == "x"


def deny_writing(monkeypatch, folder: Path) -> None:
    """Make ``os.access`` say ``folder`` cannot be written (root writes past chmod)."""
    real = os.access

    def access(path, mode, *args, **kwargs):
        if Path(path).absolute() == folder.absolute() and mode & os.W_OK:
            return False
        return real(path, mode, *args, **kwargs)

    monkeypatch.setattr(os, "access", access)


def test_a_resume_into_a_folder_that_cannot_be_written_is_refused_at_start(
    tmp_path, monkeypatch, capsys
):
    """Before: the run trained to its first checkpoint, then failed writing it."""
    run = tmp_path / "run"
    (run / "checkpoint-40").mkdir(parents=True)
    (run / "config.yaml").write_text("seed: 1\n")
    before = sorted(p.relative_to(run) for p in run.rglob("*"))
    deny_writing(monkeypatch, run / "checkpoint-40")  # one folder inside is enough
    with pytest.raises(SystemExit) as exit_info:
        tdmpc.main(["resume=true", f"output_dir={run}", *NO_LOGGING])
    assert exit_info.value.code == 2
    err = capsys.readouterr().err
    assert f"output_dir={run}: {run / 'checkpoint-40'} is not writable" in err
    assert sorted(p.relative_to(run) for p in run.rglob("*")) == before
    deny_writing(monkeypatch, run)  # and from Python, the folder itself, on a fresh run too
    cfg = compose_config("tcwm", overrides=[f"output_dir={run}", f"dataset.path={tmp_path / 'd'}"])
    with pytest.raises(OutputFolderError, match=f"{run} is not writable"):
        tcwm.run(cfg)
    assert sorted(p.relative_to(run) for p in run.rglob("*")) == before
    assert not (tmp_path / "d").exists()


def test_a_new_output_folder_is_checked_where_it_would_be_made(tmp_path, monkeypatch):
    check_output_folder(tmp_path / "a" / "b", "output_dir")  # tmp_path: writable
    assert list(tmp_path.iterdir()) == []  # the check writes nothing
    deny_writing(monkeypatch, tmp_path)
    with pytest.raises(OutputFolderError, match=rf"output_dir=.*a/b: {tmp_path} is not writable"):
        check_output_folder(tmp_path / "a" / "b", "output_dir")


def test_evaluate_refuses_a_bad_value_before_writing(tmp_path, capsys):
    run = tmp_path / "run"
    run.mkdir()
    (run / "config.yaml").write_text("recipe: lewm\nmodel: {name: cpu}\n")
    with pytest.raises(SystemExit) as exit_info:
        evaluate.main([f"run={run}", "eval.episodes=0", *NO_LOGGING])
    assert exit_info.value.code == 2
    assert "eval.episodes must be an integer >= 1, got 0." in capsys.readouterr().err
    assert sorted(p.name for p in run.iterdir()) == ["config.yaml"]
