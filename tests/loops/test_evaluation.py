from pathlib import Path

import imageio.v2 as imageio
import pytest
import torch

from tcwm_rl.envs import make_env
from tcwm_rl.loops import evaluate, make_logger, plot_learning_curve
from tcwm_rl.loops import evaluation as evaluation_module
from tcwm_rl.loops.evaluation import EvalResult, log_episode_video
from tcwm_rl.loops.online import task_summaries

# an episode's frames as log_episode_video takes them: uint8 [T, 3, H, W]
FRAMES = torch.randint(0, 256, (4, 3, 16, 16), dtype=torch.uint8)


def test_random_evaluation_writes_a_video_of_the_episode(tmp_path):
    env = make_env("dmc/cartpole-swingup", record_pixels=True, seed=0)
    logger = make_logger("csv", tmp_path, "logs")
    result = evaluate(
        env, None, episodes=1, max_steps=12, video_dir=tmp_path, video_episodes=1, logger=logger
    )
    assert len(result.returns) == 1 and result.success_rate is None
    frames = imageio.mimread(tmp_path / "eval_ep0.gif")
    assert len(frames) == 12 and frames[0].shape[:2] == (256, 256)  # video_size's default
    assert (frames[0] != frames[-1]).any()
    assert not any((tmp_path / "logs" / "videos").iterdir())  # CSV: the GIF only


def test_metaworld_evaluation_reports_success_rate():
    env = make_env("mw/reach-v3", seed=0)
    result = evaluate(env, None, episodes=2, max_steps=5)
    assert len(result.successes) == 2 and 0.0 <= result.success_rate <= 1.0


def test_evaluate_sends_its_videos_to_the_loggers_log_video(tmp_path, monkeypatch):
    pytest.importorskip("tensorboard")
    logger = make_logger("tensorboard", tmp_path, "logs")
    calls = []
    monkeypatch.setattr(logger, "log_video", lambda *args, **kwargs: calls.append((args, kwargs)))
    monkeypatch.setattr(evaluation_module, "_importable", lambda module: True)  # as if moviepy
    env = make_env("dmc/cartpole-swingup", record_pixels=True, video_size=32, seed=0)
    evaluate(env, None, 1, 5, video_dir=tmp_path, video_episodes=1, logger=logger, step=700)
    [((name, video), kwargs)] = calls
    assert name == "eval/video_ep0" and kwargs["step"] == 700
    assert video.dtype == torch.uint8 and video.shape == (1, 5, 3, 32, 32)  # [N, T, C, H, W]
    gif = torch.from_numpy(imageio.mimread(tmp_path / "eval_ep0.gif")[0]).permute(2, 0, 1)
    assert (gif.float() - video[0, 0].float()).abs().mean() < 5  # the GIF's (palette) frame


def test_a_missing_video_encoder_is_named_and_the_gif_still_written(tmp_path, monkeypatch):
    pytest.importorskip("tensorboard")
    logger = make_logger("tensorboard", tmp_path, "logs")
    monkeypatch.setattr(evaluation_module, "_importable", lambda module: False)
    with pytest.warns(UserWarning, match="TensorboardLogger.log_video needs moviepy"):
        path = log_episode_video(logger, FRAMES, tmp_path / "ep.gif", "eval/video")
    assert len(imageio.mimread(path)) == len(FRAMES)


def test_tensorboard_receives_the_video(tmp_path):
    pytest.importorskip("moviepy.editor")  # TensorBoard's add_video encodes with moviepy < 2
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    logger = make_logger("tensorboard", tmp_path, "logs")
    log_episode_video(logger, FRAMES, tmp_path / "ep.gif", "eval/video", step=3)
    logger.experiment.flush()
    acc = EventAccumulator(str(tmp_path / "logs"))
    acc.Reload()
    [image] = acc.Images("eval/video")
    assert image.step == 3 and image.encoded_image_string.startswith(b"GIF")


def test_wandb_receives_the_video(tmp_path, monkeypatch):
    pytest.importorskip("wandb")
    pytest.importorskip("moviepy")  # wandb encodes raw frames with moviepy
    monkeypatch.setenv("WANDB_SILENT", "true")
    monkeypatch.delenv("WANDB_MODE", raising=False)
    logger = make_logger("wandb", tmp_path, "logs", wandb_project="tcwm_rl_test")
    log_episode_video(logger, FRAMES, tmp_path / "ep.gif", "eval/video", step=3)
    logger.experiment.finish()
    videos: list[Path] = list(
        (tmp_path / "wandb").glob("offline-run-*/files/media/videos/**/*.gif")
    )
    assert len(videos) == 1 and len(imageio.mimread(videos[0])) == len(FRAMES)


def test_learning_curve_is_written(tmp_path):
    path = plot_learning_curve([0, 10, 20], [1.0, 5.0, 9.0], tmp_path / "curve.png", "t", 0.5)
    assert path.stat().st_size > 1000


def test_a_multitask_evaluation_splits_its_episodes_by_task():
    result = EvalResult(
        returns=[1.0, 10.0, 3.0, 20.0], successes=[1.0, 0.0, 0.0, 0.0], tasks=[0, 1, 0, 1]
    )
    parts = result.by_task()
    assert list(parts) == [0, 1] and parts[0].returns == [1.0, 3.0]
    assert parts[0].success_rate == 0.5 and parts[1].success_rate == 0.0

    class Env:
        task_names = ("mw/reach-v3", "mw/push-v3")

    summary = task_summaries(Env(), result)
    assert summary["mw/reach-v3"] == {
        "return": 2.0, "return_std": 1.0, "episodes": 2, "success": 0.5
    }  # fmt: skip
    assert summary["mw/push-v3"]["return"] == 15.0
    assert EvalResult(returns=[1.0]).by_task() == {} == task_summaries(Env(), EvalResult([1.0]))
