"""The env of evaluation videos (tcwm_rl.loops.video): frames at ``video_size`` for state and
pixel runs alike, the policy of a pixel run still observing ``image_size``."""

import imageio.v2 as imageio
from tensordict.nn import TensorDictModuleBase
from torchrl.envs.utils import check_env_specs

from tcwm_rl.envs import make_env
from tcwm_rl.loops import evaluate
from tcwm_rl.loops.video import VIDEO_KEY, make_video_env
from tcwm_rl.recipes import tdmpc
from tcwm_rl.recipes.config import compose_config


class ShapeCheckingRandomPolicy(TensorDictModuleBase):
    """Random actions; keeps the shape of every ``pixels`` observation it is given."""

    in_keys, out_keys = ["pixels"], ["action"]

    def __init__(self, env) -> None:
        super().__init__()
        self.env, self.shapes = env, set()

    def forward(self, td):
        self.shapes.add(tuple(td.get("pixels").shape))
        return self.env.rand_action(td)


def test_a_pixel_runs_video_is_rendered_at_the_video_size_and_observed_at_the_image_size(
    tmp_path,
):
    env = make_video_env(
        "dmc/cartpole-swingup", obs_type="pixels", image_size=32, video_size=96, seed=0
    )
    check_env_specs(env)  # the specs say what the steps hold: [9, 32, 32] and [3, 96, 96]
    assert env.observation_spec["pixels"].shape == (9, 32, 32)
    assert env.observation_spec[VIDEO_KEY].shape == (3, 96, 96)
    policy = ShapeCheckingRandomPolicy(env)
    evaluate(env, policy, episodes=1, max_steps=6, video_dir=tmp_path, video_episodes=1)
    assert policy.shapes == {(9, 32, 32)}  # the policy sees the observation size only
    frames = imageio.mimread(tmp_path / "eval_ep0.gif")
    assert len(frames) == 6 and frames[0].shape[:2] == (96, 96)
    # the shrunk frame is close to the frame rendered at 32 px directly
    direct = make_env("dmc/cartpole-swingup", obs_type="pixels", image_size=32, seed=0).reset()
    shrunk = env.reset()
    assert (direct["pixels"].float() - shrunk["pixels"].float()).abs().mean() < 6


def test_a_state_runs_video_is_its_record_pixels_frame():
    env = make_video_env(
        "dmc/cartpole-swingup", obs_type="state", image_size=32, video_size=48, seed=0
    )
    td = env.reset()
    assert td["pixels"].shape == (3, 48, 48) and td["observation"].shape == (5,)
    assert VIDEO_KEY not in td


def test_the_tdmpc_recipe_films_a_pixel_run_at_video_size(tmp_path, tdmpc_tiny):
    overrides = [*tdmpc_tiny, "obs=pixels", "image_size=64", "video_size=128"]
    cfg = compose_config(
        tdmpc.CONFIG_DIR,
        overrides=[*overrides, "train.video_episodes=1", f"output_dir={tmp_path}"],
    )
    loop = tdmpc.build(cfg)
    steps = loop.video_env.rollout(2)
    assert steps[VIDEO_KEY].shape == (2, 3, 128, 128)
    assert steps["pixels"].shape == (2, 9, 64, 64) == (2, *loop.env.reset()["pixels"].shape)
