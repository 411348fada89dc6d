"""The recipes' command line is hydra's: --help, --cfg job, -m sweeps, hydra's record in the
run folder, errors that name the bad key before anything is written, and a non-editable
install that finds its configs from any folder."""

import json
import os
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest
from omegaconf import OmegaConf

from tcwm_rl.loops import find_checkpoint
from tcwm_rl.recipes import collect, evaluate, lewm, tdmpc
from tcwm_rl.recipes.config import compose_config, sweep_jobs

ROOT = Path(__file__).resolve().parents[2]

# A TD-MPC2 run of a few seconds: a short-episode env, a tiny model and planner.
TINY_TDMPC = [
    "env=Pendulum-v1",
    "steps=60",
    "train.seed_steps=40",
    "train.pretrain_updates=2",
    "train.eval_every=60",
    "train.eval_episodes=1",
    "train.video_episodes=0",
    "model.latent_dim=16",
    "model.enc_dim=16",
    "model.mlp_dim=16",
    "model.num_bins=21",
    "planner.num_samples=8",
    "planner.num_elites=2",
    "planner.iterations=1",
    "planner.num_policy_samples=2",
    "batch_size=8",
    "num_threads=1",
    "progress=false",
]
# In-process runs leave logging alone: hydra's logging set-up closes the handlers in place,
# and absl's (dm_control, ogbench) would then close pytest's captured stream.
NO_LOGGING = ["hydra/job_logging=none", "hydra/hydra_logging=none"]


def test_help_lists_the_groups_and_keys(capsys):
    with pytest.raises(SystemExit) as exit_info:
        lewm.main(["--help", *NO_LOGGING])
    assert exit_info.value.code == 0
    out = capsys.readouterr().out
    assert "env: cube, pusht, reacher, tworoom" in out and "model: cpu, paper" in out
    assert "sigreg_weight: 0.1" in out
    assert out.startswith("lewm")  # the app is named after its recipe


def test_cfg_job_prints_the_composed_config(capsys):
    tdmpc.main(["--cfg", "job", "model=1M", "seed=7", *NO_LOGGING])
    cfg = OmegaConf.create(capsys.readouterr().out)
    assert cfg.model.name == "1M" and cfg.model.latent_dim == 128 and cfg.seed == 7
    assert "hydra" not in cfg


@pytest.mark.parametrize(
    "override, named",
    [("planer.num_samples=3", "planer"), ("model=7M", "model/7M"), ("model=9", "model")],
)
def test_a_bad_override_exits_naming_it_before_writing(
    tmp_path, monkeypatch, capsys, override, named
):
    monkeypatch.chdir(tmp_path)
    with pytest.raises(SystemExit) as exit_info:
        tdmpc.main(["-m", override, "seed=1,2", *NO_LOGGING])
    assert exit_info.value.code == 2
    err = capsys.readouterr().err
    assert (
        named in err
        and "Valid keys: action_repeat" in err
        and "model: 19M, 1M, 317M, 48M, 5M, cpu" in err
    )
    assert "Traceback" not in err
    assert list(tmp_path.iterdir()) == []  # nothing written


def test_sweep_jobs_hold_each_value_once_beside_the_first_of_the_others():
    jobs = list(sweep_jobs(["seed=3,1", "model=1M", "hydra.verbose=true", "steps=range(5,7)"]))
    assert jobs == [
        ["seed=3", "model=1M", "steps=5"],  # the first job: hydra's own keys left out
        ["seed=1", "model=1M", "steps=5"],
        ["seed=3", "model=1M", "steps=6"],
    ]


def test_a_sweep_makes_one_run_folder_per_job_with_hydras_record(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    tdmpc.main(["-m", "seed=1,2", *TINY_TDMPC, *NO_LOGGING])
    runs = tmp_path / "runs" / "tdmpc"
    assert sorted(p.name for p in runs.iterdir()) == [
        "Pendulum-v1-state-s1",
        "Pendulum-v1-state-s2",
        "multirun",
    ]
    for seed in (1, 2):
        run = runs / f"Pendulum-v1-state-s{seed}"
        assert find_checkpoint(run).is_dir()
        assert OmegaConf.load(run / "config.yaml").seed == seed
        assert f"seed={seed}" in (run / ".hydra" / "overrides.yaml").read_text()
    assert capsys.readouterr().out.count("[tdmpc] Pendulum-v1") == 2


def test_output_dir_wins_and_is_hydras_run_dir(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    collect.main(
        [
            "episodes=1",
            "episode_steps=2",
            "image_size=16",
            "out=data",
            "progress=false",
            *NO_LOGGING,
        ]
    )
    assert sorted(p.name for p in tmp_path.iterdir()) == ["data"]  # no hydra record, no log
    tdmpc.main([*TINY_TDMPC, "output_dir=elsewhere/run", *NO_LOGGING])
    assert (tmp_path / "elsewhere" / "run" / ".hydra" / "config.yaml").is_file()
    assert not (tmp_path / "runs").exists()


def test_a_named_error_inside_a_job_ends_it_on_one_line(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    args = ["episodes=1", "episode_steps=2", "image_size=16", "out=data", "progress=false"]
    collect.main([*args, *NO_LOGGING])
    pixels = tmp_path / "data" / "steps" / "pixels.memmap"
    pixels.write_bytes(pixels.read_bytes()[:100])  # a truncated storage file
    capsys.readouterr()
    with pytest.raises(SystemExit) as end:
        collect.main([*args, *NO_LOGGING])  # the same dataset, collected again
    assert end.value.code == 1
    err = capsys.readouterr().err
    assert err.startswith("tcwm-collect: DatasetError: ") and "pixels.memmap" in err
    assert "Traceback" not in err and len(err.strip().splitlines()) == 1
    assert pixels.stat().st_size == 100


@pytest.mark.slow
def test_a_non_editable_install_runs_from_an_empty_folder(tmp_path):
    """The wheel (what ``pip install .`` installs) holds the configs: its recipes run from a
    folder that is not the repository."""
    wheels = tmp_path / "wheels"
    subprocess.run(
        [sys.executable, "-m", "pip", "wheel", "-q", "--no-deps", "-w", str(wheels), str(ROOT)],
        check=True,
    )
    (wheel,) = wheels.glob("tcwm_rl-*.whl")
    site = tmp_path / "site"
    zipfile.ZipFile(wheel).extractall(site)
    assert (
        "tcwm-tdmpc = tcwm_rl.recipes.tdmpc:main"
        in next(site.glob("tcwm_rl-*.dist-info/entry_points.txt")).read_text()
    )
    empty = tmp_path / "empty"
    empty.mkdir()
    env = {**os.environ, "PYTHONPATH": str(site)}

    def run(*args: str) -> str:
        done = subprocess.run(
            [sys.executable, *args], cwd=empty, env=env, capture_output=True, text=True, check=True
        )
        return done.stdout

    assert run("-c", "import tcwm_rl; print(tcwm_rl.__file__)").startswith(str(site))
    assert "model: cpu, paper" in run("-m", "tcwm_rl.recipes.lewm", "--help")
    run("-m", "tcwm_rl", "collect", "episodes=1", "episode_steps=2", "image_size=16", "out=d")
    assert (empty / "d" / "meta.json").is_file()


def test_evaluate_has_hydras_command_line_over_the_runs_config(
    tmp_path, monkeypatch, capsys, lewm_tiny
):
    run = tmp_path / "run"
    lewm.run(
        compose_config(
            "lewm",
            overrides=[*lewm_tiny, f"dataset.path={tmp_path / 'data'}", f"output_dir={run}"]
            + ["train.steps=2", "eval.episodes=1", "eval.videos=0"],
        )
    )
    capsys.readouterr()
    evaluate.main([f"run={run}", "--cfg", "job", "eval.episodes=3", *NO_LOGGING])
    assert OmegaConf.create(capsys.readouterr().out).eval.episodes == 3  # the run's config
    with pytest.raises(SystemExit) as exit_info:
        evaluate.main([f"run={run}", "planner.nope=3", *NO_LOGGING])
    assert exit_info.value.code == 2 and "planner.nope" in capsys.readouterr().err
    out = tmp_path / "sweep"
    evaluate.main(
        [f"run={run}", f"out={out}", "-m", "eval.seed=0,1", "eval.episodes=1", *NO_LOGGING]
    )
    for job in ("0", "1"):
        assert json.loads((out / job / "eval.json").read_text())["planner"]["episodes"] == 1
        assert (out / job / ".hydra" / "overrides.yaml").is_file()
