import pytest

from tcwm_rl.loops import make_logger


def test_csv_logger_writes_one_file_per_scalar(tmp_path):
    logger = make_logger("csv", tmp_path, "logs")
    logger.log_scalar("eval/return", 12.5, step=100)
    logger.log_scalar("eval/return", 20.0, step=200)
    rows = (tmp_path / "logs" / "scalars" / "eval" / "return.csv").read_text().split()
    assert rows == ["100,12.5", "200,20.0"]


def test_wandb_logger_runs_offline(tmp_path, monkeypatch):
    pytest.importorskip("wandb")
    monkeypatch.setenv("WANDB_SILENT", "true")
    logger = make_logger(
        "wandb", tmp_path, "logs", wandb_mode="offline", wandb_project="tcwm_rl_test"
    )
    logger.log_scalar("eval/return", 1.0, step=1)
    logger.experiment.finish()
    assert any((tmp_path / "wandb").glob("offline-run-*"))


def test_unknown_backend_lists_the_valid_ones(tmp_path):
    with pytest.raises(ValueError, match="valid: csv, wandb, tensorboard"):
        make_logger("mlflowish", tmp_path, "logs")
