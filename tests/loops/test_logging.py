import re
from pathlib import Path

import pytest
from omegaconf import OmegaConf

from tcwm_rl.loops import make_logger, trim_csv_scalars
from tcwm_rl.loops.logging import WANDB_ID_FILE, flat_hparams
from tcwm_rl.utils import imports

CONFIG = {"env": "dmc/cartpole-swingup", "seed": 3, "train": {"eval_every": 500}, "ids": [1, 2]}
# CONFIG as every backend receives it: one level of dotted keys, lists as text
FLAT = {"env": "dmc/cartpole-swingup", "seed": 3, "train.eval_every": 500, "ids": "[1, 2]"}


def test_csv_logger_writes_one_file_per_scalar(tmp_path):
    logger = make_logger("csv", tmp_path, "logs")
    logger.log_scalar("eval/return", 12.5, step=100)
    logger.log_scalar("eval/return", 20.0, step=200)
    rows = (tmp_path / "logs" / "scalars" / "eval" / "return.csv").read_text().split()
    assert rows == ["100,12.5", "200,20.0"]


def test_trim_drops_rows_after_the_step_and_a_torn_last_line(tmp_path):
    logger = make_logger("csv", tmp_path, "logs")
    for step in (100, 200, 300):
        logger.log_scalar("train/loss", step / 100, step=step)
    logger.log_scalar("eval/return", 5.0, step=200)
    returns = tmp_path / "logs" / "scalars" / "eval" / "return.csv"
    with returns.open("a") as f:
        f.write("30")  # a write cut short by a kill
    trim_csv_scalars(make_logger("csv", tmp_path, "logs"), last_step=200)
    loss = (tmp_path / "logs" / "scalars" / "train" / "loss.csv").read_text()
    assert loss.split() == ["100,1.0", "200,2.0"]
    assert returns.read_text() == "200,5.0\n"
    trim_csv_scalars(None, last_step=0)  # no logger: nothing to do


def test_flat_hparams_resolves_and_flattens():
    cfg = OmegaConf.create({**CONFIG, "name": "${env}-s${seed}"})
    assert flat_hparams(cfg) == {**FLAT, "name": "dmc/cartpole-swingup-s3"}


def test_csv_logs_the_config_once_at_the_start(tmp_path):
    make_logger("csv", tmp_path, "logs", config=OmegaConf.create(CONFIG))
    hparams = tmp_path / "logs" / "texts" / "hparams0.txt"
    assert hparams.read_text().splitlines() == [f"{k}: {v}" for k, v in sorted(FLAT.items())]
    hparams.unlink()
    make_logger("csv", tmp_path, "logs", config=OmegaConf.create(CONFIG), resume=True)
    assert not hparams.exists()  # a resumed run keeps the record of its start


def _tensorboard_hparams(log_dir: Path) -> dict:
    """The hyperparameters in the TensorBoard event files under ``log_dir``."""
    from tensorboard.backend.event_processing.event_file_loader import EventFileLoader
    from tensorboard.plugins.hparams import metadata

    found = {}
    for events in log_dir.rglob("events.out.tfevents.*"):
        for event in EventFileLoader(str(events)).Load():
            for value in event.summary.value:
                if value.tag != metadata.SESSION_START_INFO_TAG:
                    continue
                start = metadata.parse_session_start_info_plugin_data(
                    value.metadata.plugin_data.content
                )
                for key, hparam in start.hparams.items():
                    found[key] = getattr(hparam, hparam.WhichOneof("kind"))
    return found


def test_tensorboard_logs_scalars_and_the_config(tmp_path):
    pytest.importorskip("tensorboard")
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    logger = make_logger("tensorboard", tmp_path, "logs", config=OmegaConf.create(CONFIG))
    logger.log_scalar("eval/return", 7.5, step=10)
    logger.experiment.flush()
    assert _tensorboard_hparams(tmp_path / "logs") == FLAT
    acc = EventAccumulator(str(tmp_path / "logs"))
    acc.Reload()
    assert [(e.step, e.value) for e in acc.Scalars("eval/return")] == [(10, 7.5)]


def _wandb_run_ids(out: Path) -> list[str]:
    """The run id of each offline run folder (``offline-run-<date>_<time>-<id>``)."""
    # a second folder started within the same second gets a suffix: offline-run-<...>-<id>-1
    names = [run.name for run in (out / "wandb").glob("offline-run-*")]
    return sorted(re.match(r"offline-run-\d{8}_\d{6}-([^-]+)", name).group(1) for name in names)


@pytest.fixture
def wandb_offline(monkeypatch):
    pytest.importorskip("wandb")
    monkeypatch.setenv("WANDB_SILENT", "true")
    monkeypatch.delenv("WANDB_MODE", raising=False)  # TorchRL sets it; undone after the test


def test_wandb_offline_logs_the_config_and_resume_continues_the_run(tmp_path, wandb_offline):
    def run(resume: bool) -> str:
        logger = make_logger(
            "wandb",
            tmp_path,
            "logs",
            wandb_mode="offline",
            wandb_project="tcwm_rl_test",
            config=OmegaConf.create(CONFIG),
            resume=resume,
        )
        config = dict(logger.experiment.config)
        logger.log_scalar("eval/return", 1.0, step=1)
        logger.experiment.finish()
        if not resume:  # a resumed run keeps the config of its start (offline: on sync)
            assert {k: config[k] for k in FLAT} == FLAT
        return logger.experiment.id

    first = run(resume=False)
    assert (tmp_path / WANDB_ID_FILE).read_text() == first
    assert run(resume=True) == first  # the same wandb run, in a second offline folder
    assert _wandb_run_ids(tmp_path) == [first, first]
    assert run(resume=False) != first  # a new run gets a new id


def test_mlflow_logs_scalars_and_the_config_to_a_local_file_store(tmp_path, monkeypatch):
    mlflow = pytest.importorskip("mlflow")
    # absent during the test (make_logger sets it) and after it (setenv records it absent)
    monkeypatch.setenv("MLFLOW_ALLOW_FILE_STORE", "")
    monkeypatch.delenv("MLFLOW_ALLOW_FILE_STORE")
    logger = make_logger("mlflow", tmp_path, "logs", config=OmegaConf.create(CONFIG))
    try:
        logger.log_scalar("eval/return", 7.5, step=10)
        logger.log_scalar("eval/return", 9.0, step=20)
        run_id = logger.experiment.info.run_id
    finally:
        mlflow.end_run()
    client = mlflow.MlflowClient(tracking_uri=tmp_path.as_uri())  # read back from the files
    history = client.get_metric_history(run_id, "eval/return")
    assert [(m.step, m.value) for m in history] == [(10, 7.5), (20, 9.0)]
    assert client.get_run(run_id).data.params == {k: str(v) for k, v in FLAT.items()}


@pytest.mark.parametrize(
    "backend, module", [("wandb", "wandb"), ("tensorboard", "tensorboard"), ("mlflow", "mlflow")]
)
def test_missing_backend_names_its_extra(tmp_path, monkeypatch, backend, module):
    real_import = imports.importlib.import_module

    def import_module(name, *args):
        if name == module:
            raise ModuleNotFoundError(f"No module named {name!r}", name=name)
        return real_import(name, *args)

    monkeypatch.setattr(imports.importlib, "import_module", import_module)
    with pytest.raises(ImportError) as err:
        make_logger(backend, tmp_path, "logs")
    message = str(err.value)
    assert f"pip install 'tcwm_rl[{backend}]'" in message and "\n" not in message


def test_unknown_backend_lists_the_valid_ones(tmp_path):
    with pytest.raises(ValueError, match="valid: csv, wandb, tensorboard, mlflow"):
        make_logger("mlflowish", tmp_path, "logs")
