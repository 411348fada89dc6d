"""Goal-latent planning (CEM + GoalLatentCost, window-aware world models) and LeWM's
goal-reaching evaluation protocol."""

import numpy as np
import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule, TensorDictModuleBase
from torch import nn

from tcwm_rl.data import collect_dataset, load_dataset
from tcwm_rl.envs import make_goal_gym_env, tworoom_expert
from tcwm_rl.envs.tworoom import DEFAULT_SUCCESS_RADIUS
from tcwm_rl.loops import GoalTask, RandomBlockPolicy, evaluate_goal_reaching, sample_goal_tasks
from tcwm_rl.models import LatentWorldModel
from tcwm_rl.planners import GoalLatentCost, LatentMPC

LATENT, ACTION = 2, 2


class WindowPointDynamics(nn.Module):
    """Known window dynamics: each position's next latent is its latent + 0.1 * action."""

    def forward(self, latents: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        return latents + 0.1 * actions


class PointDynamics(nn.Module):
    def forward(self, latent: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        return latent + 0.1 * action


class TanhLinearDynamics(nn.Module):
    """A window dynamics with matmuls (what autocast changes)."""

    def __init__(self, latent: int, action: int) -> None:
        super().__init__()
        self.net = nn.Linear(latent + action, latent)

    def forward(self, latents: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        return torch.tanh(self.net(torch.cat([latents, actions], -1)))


def point_world_model(history: int) -> LatentWorldModel:
    dynamics = WindowPointDynamics() if history > 1 else PointDynamics()
    return LatentWorldModel(
        encoder=TensorDictModule(nn.Identity(), in_keys=["pixels"], out_keys=["latent"]),
        dynamics=TensorDictModule(
            dynamics, in_keys=["latent", "action"], out_keys=[("next", "latent")]
        ),
        history=history,
    )


def cem(world_model: LatentWorldModel, **kwargs) -> LatentMPC:
    settings = dict(
        horizon=5,
        num_samples=200,
        num_elites=20,
        iterations=8,
        num_policy_samples=0,
        schedule="cem",
        max_std=1.0,
        goal_keys={"pixels": "goal_pixels"},
    )
    settings.update(kwargs)
    return LatentMPC(world_model, GoalLatentCost(), ACTION, **settings)


def obs(state: torch.Tensor, goal: torch.Tensor, is_init: bool) -> TensorDict:
    return TensorDict(
        {
            "pixels": state,
            "goal_pixels": goal,
            "is_init": torch.full((state.shape[0], 1), is_init),
        },
        batch_size=[state.shape[0]],
    )


@pytest.mark.parametrize("history", [1, 3])
def test_cem_reaches_the_goal_latent_of_a_known_model(history):
    torch.manual_seed(0)
    planner = cem(point_world_model(history))
    state = torch.tensor([[0.0, 0.0], [0.5, -0.5]])
    goal = torch.tensor([[0.6, -0.4], [-0.3, 0.2]])
    start_dist = (state - goal).norm(dim=-1)
    for step in range(12):
        action = planner(obs(state, goal, is_init=step == 0)).get("action")
        assert action.abs().max() <= 1.0
        state = state + 0.1 * action  # the true system is the model
    assert ((state - goal).norm(dim=-1) < 0.1 * start_dist).all()


def test_bf16_autocast_planning_matches_float32_closely():
    torch.manual_seed(0)
    wm = LatentWorldModel(
        encoder=TensorDictModule(nn.Linear(LATENT, 16), in_keys=["pixels"], out_keys=["latent"]),
        dynamics=TensorDictModule(
            TanhLinearDynamics(16, ACTION), in_keys=["latent", "action"], out_keys=["next"]
        ),
        history=3,
    )
    state, goal = torch.zeros(3, LATENT), torch.randn(3, LATENT)
    seen = set()
    wm.dynamics.module.net.register_forward_hook(lambda m, i, out: seen.add(out.dtype))
    actions = {}
    for dtype in (None, "bfloat16"):
        seen.clear()
        torch.manual_seed(1)
        actions[dtype] = cem(wm, autocast_dtype=dtype)(obs(state, goal, True)).get("action")
        assert seen == {torch.bfloat16 if dtype else torch.float32}  # the matmuls' precision
    assert actions["bfloat16"].dtype == torch.float32
    assert (actions["bfloat16"] - actions[None]).abs().max() < 0.25
    with pytest.raises(ValueError, match="autocast_dtype"):
        cem(wm, autocast_dtype="int8")


def test_window_rollout_matches_the_dynamics_on_the_full_sequence():
    torch.manual_seed(0)

    class Mixing(nn.Module):  # depends on the whole causal window
        def forward(self, latents, actions):
            return torch.cumsum(latents, dim=-2) * 0.5 + actions

    wm = LatentWorldModel(
        encoder=TensorDictModule(nn.Identity(), in_keys=["pixels"], out_keys=["latent"]),
        dynamics=TensorDictModule(Mixing(), in_keys=["latent", "action"], out_keys=["next"]),
        history=3,
    )
    past_z, past_a = torch.randn(4, 2, LATENT), torch.randn(4, 2, ACTION)
    z, actions = torch.randn(4, LATENT), torch.randn(4, 3, ACTION)
    out = wm.rollout(z, actions, past_z, past_a)
    assert out.shape == (4, 4, LATENT)
    assert torch.equal(out[:, 0], z)
    window_z = torch.cat([past_z, z[:, None]], 1)
    window_a = torch.cat([past_a, actions[:, :1]], 1)
    assert torch.allclose(out[:, 1], Mixing()(window_z, window_a)[:, -1])
    # the second prediction sees the last 3 latents: past_z[1], z and the first prediction
    window_z = torch.stack([past_z[:, 1], z, out[:, 1]], 1)
    window_a = torch.cat([past_a[:, 1:], actions[:, :2]], 1)
    assert torch.allclose(out[:, 2], Mixing()(window_z, window_a)[:, -1])
    with pytest.raises(ValueError, match="past_actions"):
        wm.rollout(z, actions, past_z, past_a[:, :1])


def test_planner_keeps_the_window_and_resets_it_with_the_episode():
    planner = cem(point_world_model(3), iterations=1)
    windows, rollout = [], planner.world_model.rollout

    def spy(latent, actions, past_latents=None, past_actions=None):  # one rollout per plan
        windows.append(None if past_latents is None else (past_latents, past_actions))
        return rollout(latent, actions, past_latents, past_actions)

    planner.world_model.rollout = spy
    state, goal = torch.zeros(2, LATENT), torch.ones(2, LATENT)
    for step in range(4):
        planner(obs(state, goal, is_init=step == 0))
        if step == 0:
            assert windows[-1] is None  # nothing observed before the first frame
            continue
        past_z, past_a = windows[-1]  # [envs, candidates (broadcast), frames, dim]
        assert past_z.shape == (2, 1, min(step, 2), LATENT)
        assert past_a.shape == (2, 1, min(step, 2), ACTION)
    planner(obs(state, goal, is_init=True))
    assert windows[-1] is None  # a new episode starts an empty window
    mixed = obs(state, goal, is_init=False)
    mixed["is_init"][0] = True
    with pytest.raises(ValueError, match="reset together"):
        planner(mixed)


def test_goal_is_encoded_once_per_episode():
    planner = cem(point_world_model(1), iterations=2)
    goals = []  # the goal latent the cost gets, at every iteration of every plan
    planner.cost.register_forward_pre_hook(
        lambda cost, args: goals.append(args[0].get("goal_latent")[:, 0].clone())
    )
    state = torch.zeros(1, LATENT)
    planner(obs(state, torch.ones(1, LATENT), is_init=True))
    assert torch.equal(goals[-1], torch.ones(1, LATENT))
    planner(obs(state, torch.full((1, LATENT), -5.0), is_init=False))
    assert torch.equal(goals[-1], torch.ones(1, LATENT))  # cached for the episode
    planner(obs(state, torch.full((1, LATENT), -5.0), is_init=True))
    assert torch.equal(goals[-1], torch.full((1, LATENT), -5.0))


def test_goal_keys_must_cover_the_encoder_keys():
    with pytest.raises(ValueError, match="goal_keys"):
        cem(point_world_model(1), goal_keys={"proprio": "goal_proprio"})


@pytest.fixture(scope="module")
def tworoom_dataset(tmp_path_factory):
    path = tmp_path_factory.mktemp("tworoom")
    collect_dataset(path, "tworoom", episodes=6, episode_steps=12, image_size=16, progress=False)
    return load_dataset(path)


def test_goal_tasks_take_the_goal_exactly_the_offset_later(tworoom_dataset):
    tasks = sample_goal_tasks(tworoom_dataset, torch.tensor([4, 5]), 20, goal_offset=25, seed=1)
    assert {t.episode for t in tasks} <= {4, 5}
    for task in tasks:
        rows = tworoom_dataset.episode(task.episode)
        assert np.array_equal(task.start_state, rows["state"][task.step].numpy())
        assert np.array_equal(task.goal_state, rows["state"][task.step + 5].numpy())
    env = make_goal_gym_env("tworoom", image_size=16)
    first, _ = env.reset(options={"state": tasks[0].start_state, "goal_state": tasks[0].goal_state})
    assert np.allclose(first["proprio"], tasks[0].start_state)
    assert np.allclose(first["goal_proprio"], tasks[0].goal_state)
    with pytest.raises(ValueError, match="multiple of the dataset's frame_skip"):
        sample_goal_tasks(tworoom_dataset, torch.tensor([0]), 1, goal_offset=7)
    with pytest.raises(ValueError, match="does not fit"):
        sample_goal_tasks(tworoom_dataset, torch.tensor([0]), 1, goal_offset=60)


class ExpertBlockPolicy(TensorDictModuleBase):
    """An oracle that reads proprio and goal_proprio: the protocol's upper reference."""

    in_keys = ["proprio", "goal_proprio"]
    out_keys = ["action"]

    def __init__(self, frame_skip: int) -> None:
        super().__init__()
        self.frame_skip = frame_skip

    def reset(self) -> None:
        pass

    def forward(self, td):
        rng = np.random.default_rng(0)
        blocks = []
        for state, goal in zip(td["proprio"].numpy(), td["goal_proprio"].numpy(), strict=True):
            pos, block = state.copy(), []
            for _ in range(self.frame_skip):  # open loop within the block, as a planner would
                action = tworoom_expert(pos, goal, rng, noise=0.0)
                pos = pos + 0.05 * action
                block.append(action)
            blocks.append(np.concatenate(block))
        td.set("action", torch.as_tensor(np.stack(blocks)))
        return td


def test_protocol_separates_an_oracle_from_random_actions(tworoom_dataset, tmp_path):
    tasks = sample_goal_tasks(tworoom_dataset, torch.arange(6), 20, goal_offset=25, seed=0)

    def make_env():
        return make_goal_gym_env("tworoom", image_size=16)

    oracle = evaluate_goal_reaching(
        make_env,
        tasks,
        ExpertBlockPolicy(5),
        frame_skip=5,
        budget=50,
        num_envs=7,
        video_dir=tmp_path,
        num_videos=2,
    )
    random = evaluate_goal_reaching(
        make_env, tasks, RandomBlockPolicy(10), frame_skip=5, budget=50, num_envs=7
    )
    assert len(oracle.successes) == len(random.successes) == 20
    assert oracle.success_rate >= 0.9
    assert random.success_rate < oracle.success_rate - 0.3
    low, high = oracle.confidence_interval
    assert low <= oracle.success_rate <= high
    records = oracle.task_records(tasks)
    assert [r["success"] for r in records] == oracle.successes
    for record, held_by_random in zip(records, random.held_at_start, strict=True):
        assert (record["success_step"] is not None) == record["success"]
        start_gap = np.hypot(*np.subtract(record["start_state"][:2], record["goal_state"][:2]))
        assert record["held_at_start"] == held_by_random == (start_gap < DEFAULT_SUCCESS_RADIUS)
        gap = np.hypot(*np.subtract(record["final_state"][:2], record["goal_state"][:2]))
        if record["success"]:
            assert 1 <= record["success_step"] <= 50
            assert gap < DEFAULT_SUCCESS_RADIUS  # stopped at the goal
        else:
            assert gap >= DEFAULT_SUCCESS_RADIUS
    assert oracle.summary()["held_at_start"] == sum(r["held_at_start"] for r in records)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["task000.gif", "task001.gif"]
    here, far = np.array([0.2, 0.5]), np.array([0.8, 0.5])  # far: the other room
    trivial = [GoalTask(0, 0, here, here.copy()), GoalTask(0, 0, here, far)]
    kept = evaluate_goal_reaching(make_env, trivial, RandomBlockPolicy(10), frame_skip=5, budget=5)
    assert kept.held_at_start == [True, False] and kept.successes[0]
    assert kept.summary()["held_at_start"] == 1
    with pytest.raises(ValueError, match="multiple of frame_skip"):
        evaluate_goal_reaching(make_env, tasks, RandomBlockPolicy(10), frame_skip=5, budget=52)
