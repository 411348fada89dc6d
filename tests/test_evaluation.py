import imageio.v2 as imageio

from tcwm_rl.envs import make_env
from tcwm_rl.loops import evaluate, plot_learning_curve


def test_random_evaluation_writes_a_video_of_the_episode(tmp_path):
    env = make_env("dmc/cartpole-swingup", record_pixels=True, seed=0)
    result = evaluate(env, None, episodes=1, max_steps=12, video_dir=tmp_path, video_episodes=1)
    assert len(result.returns) == 1 and result.success_rate is None
    frames = imageio.mimread(tmp_path / "eval_ep0.gif")
    assert len(frames) == 12 and frames[0].shape[:2] == (64, 64)
    assert (frames[0] != frames[-1]).any()


def test_metaworld_evaluation_reports_success_rate():
    env = make_env("mw/reach-v3", seed=0)
    result = evaluate(env, None, episodes=2, max_steps=5)
    assert len(result.successes) == 2 and 0.0 <= result.success_rate <= 1.0


def test_learning_curve_is_written(tmp_path):
    path = plot_learning_curve([0, 10, 20], [1.0, 5.0, 9.0], tmp_path / "curve.png", "t", 0.5)
    assert path.stat().st_size > 1000
