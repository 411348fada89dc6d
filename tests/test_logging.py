import pytest

from tcwm_rl.loops import make_logger, trim_csv_scalars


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
