"""LeWM's reference evaluation protocol (stable-worldmodel 0.1.1): the planning cadence
(receding horizon 5 of 5: 2 solves per 50-step episode, the plan's blocks executed in order),
plans from one observed frame, tasks drawn from the rows of the dataset, and z-scored actions
de-normalised before ``env.step``."""

import gymnasium
import numpy as np
import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule, TensorDictModuleBase
from torch import nn

from tcwm_rl.data import ActionNormalizer, DatasetMeta, OfflineDataset
from tcwm_rl.loops import GoalTask, evaluate_goal_reaching, sample_dataset_tasks
from tcwm_rl.models import LatentWorldModel
from tcwm_rl.planners import GoalLatentCost, LatentMPC

LATENT, ACTION, FRAME_SKIP, BUDGET = 2, 2, 5, 50
BLOCK = ACTION * FRAME_SKIP


class PixelLatent(nn.Module):
    """The latent of a frame: its first pixel's first two channels."""

    def forward(self, pixels: torch.Tensor) -> torch.Tensor:
        return pixels[..., :LATENT, 0, 0].float()


class WindowMixing(nn.Module):
    """A window dynamics whose prediction depends on the whole window."""

    def forward(self, latents: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        return latents.cumsum(-2) * 0.5 + 0.01 * actions[..., :LATENT]


def window_world_model() -> LatentWorldModel:
    return LatentWorldModel(
        encoder=TensorDictModule(PixelLatent(), in_keys=["pixels"], out_keys=["latent"]),
        dynamics=TensorDictModule(
            WindowMixing(), in_keys=["latent", "action"], out_keys=[("next", "latent")]
        ),
        history=3,
    )


def reference_planner(cost: nn.Module | None = None, **settings) -> LatentMPC:
    """CEM with the reference's cadence: horizon 5, receding horizon 5, history 1."""
    config = dict(
        schedule="cem",
        horizon=5,
        num_samples=16,
        num_elites=4,
        iterations=2,
        num_policy_samples=0,
        max_std=1.0,
        clamp_actions=False,
        receding_horizon=5,
        history=1,
        goal_keys={"pixels": "goal_pixels"},
    )
    cost = cost if cost is not None else GoalLatentCost()
    return LatentMPC(window_world_model(), cost, BLOCK, **{**config, **settings})


class StepEnv(gymnasium.Env):
    """A goal env whose frame shows the step count; records every action it is given and
    never succeeds."""

    def __init__(self) -> None:
        self.actions: list[np.ndarray] = []
        self.t = 0

    def _obs(self) -> dict[str, np.ndarray]:
        pixels = np.full((4, 4, 3), self.t, dtype=np.uint8)
        zeros = np.zeros(2, dtype=np.float32)
        return {
            "pixels": pixels,
            "goal_pixels": np.full((4, 4, 3), 9, dtype=np.uint8),
            "proprio": zeros,
            "goal_proprio": zeros,
        }

    def reset(self, *, seed=None, options=None):
        self.t = 0
        return self._obs(), {"success": False, "state": np.zeros(2)}

    def step(self, action):
        self.actions.append(np.asarray(action).copy())
        self.t += 1
        return self._obs(), 0.0, False, False, {"success": False, "state": np.zeros(2)}


class PlanRecorder(TensorDictModuleBase):
    """Passes calls to ``planner`` and keeps each solve's plan (its mean ``[B, T, A]``)."""

    def __init__(self, planner: LatentMPC) -> None:
        super().__init__()
        self.planner, self.plans = planner, []
        self.in_keys, self.out_keys = planner.in_keys, planner.out_keys

    @property
    def num_solves(self) -> int:
        return self.planner.num_solves

    def reset(self) -> None:
        self.planner.reset()

    def forward(self, td):
        before = self.planner.num_solves
        td = self.planner(td)
        if self.planner.num_solves > before:
            self.plans.append(self.planner.warm_start_mean.clone())
        return td


def run_protocol(policy, num_tasks: int = 2, **kwargs):
    envs: list[StepEnv] = []

    def make_env() -> StepEnv:
        envs.append(StepEnv())
        return envs[-1]

    tasks = [GoalTask(0, 0, np.zeros(2), np.zeros(2)) for _ in range(num_tasks)]
    result = evaluate_goal_reaching(
        make_env, tasks, policy, frame_skip=FRAME_SKIP, budget=BUDGET, num_envs=2, **kwargs
    )
    return result, envs


def test_receding_horizon_5_solves_twice_per_episode_and_executes_the_plans_blocks_in_order():
    torch.manual_seed(0)
    recorder = PlanRecorder(reference_planner())
    result, envs = run_protocol(recorder)
    assert result.solves == [2, 2]  # 50 env steps = 10 blocks, 5 per solve
    assert len(recorder.plans) == 2 and len(result.plan_seconds) == 2  # timed per solve
    assert result.summary()["solves_per_episode"] == 2
    assert len(result.episode_plan_seconds) == 2 and result.episode_plan_seconds[0] > 0
    plan = torch.cat(recorder.plans, dim=1)  # [envs, 10 blocks, BLOCK]: both plans in turn
    for i, env in enumerate(envs):
        executed = torch.as_tensor(np.stack(env.actions)).reshape(10, BLOCK)
        assert torch.allclose(executed, plan[i])


class FirstCandidates(GoalLatentCost):
    """The goal cost, keeping each solve's candidate 0 (``action [B, T, A]``): with
    ``mean_candidate`` the mean that solve starts from."""

    def __init__(self) -> None:
        super().__init__()
        self.seen: list[torch.Tensor] = []

    def forward(self, td):
        self.seen.append(td.get("action")[:, 0].clone())
        return super().forward(td)


def test_receding_horizon_shifts_the_warm_start_by_the_executed_blocks():
    torch.manual_seed(0)
    cost = FirstCandidates()
    planner = reference_planner(cost, receding_horizon=2, iterations=1, mean_candidate=True)
    frame = torch.zeros(1, 3, 4, 4, dtype=torch.uint8)
    td = TensorDict({"pixels": frame, "goal_pixels": frame + 1}, [1])
    first = planner(td.clone())["action"]  # solves; executes block 0 of its plan
    plan = planner.warm_start_mean.clone()
    assert torch.equal(first, plan[:, 0]) and len(cost.seen) == 1
    assert torch.equal(planner(td.clone())["action"], plan[:, 1])  # block 1: no new solve
    assert len(cost.seen) == 1
    planner(td.clone())  # two blocks executed: the next solve starts from the plan shifted by 2
    assert len(cost.seen) == 2
    expected = torch.cat([plan[:, 2:], torch.zeros_like(plan[:, :2])], dim=1)
    assert torch.equal(cost.seen[-1], expected)


def spy_rollouts(planner: LatentMPC) -> list:
    """The ``past_latents`` of every rollout the planner makes."""
    seen, rollout = [], planner.world_model.rollout

    def spy(latent, actions, past_latents=None, past_actions=None):
        seen.append(past_latents)
        return rollout(latent, actions, past_latents, past_actions)

    planner.world_model.rollout = spy
    return seen


def test_history_1_plans_from_the_current_frame_only():
    torch.manual_seed(0)
    planner = reference_planner(history=1)
    seen = spy_rollouts(planner)
    run_protocol(planner)
    assert seen and all(past is None for past in seen)


def test_a_window_with_a_receding_horizon_keeps_the_frames_it_executed_through():
    torch.manual_seed(0)
    planner = reference_planner(history=None)  # the model's window: 3 frames
    seen = spy_rollouts(planner)
    run_protocol(planner, num_tasks=1)
    # the second solve (env step 25) sees the frames of blocks 3 and 4 (env steps 15, 20)
    second = [past for past in seen if past is not None]
    assert second and all(p.shape[-2] == 2 for p in second)
    assert torch.equal(second[0][0, 0, :, 0], torch.tensor([15.0, 20.0]))


def test_receding_horizon_is_checked():
    with pytest.raises(ValueError, match="receding_horizon must be in"):
        reference_planner(receding_horizon=6)
    with pytest.raises(ValueError, match="schedule='cem'"):
        reference_planner(schedule="mppi")
    with pytest.raises(ValueError, match="exceeds the world model's window"):
        reference_planner(history=4)


class ConstantPolicy(TensorDictModuleBase):
    """Writes the same action block, ``value``, every call."""

    in_keys, out_keys = ["pixels"], ["action"]

    def __init__(self, value: torch.Tensor) -> None:
        super().__init__()
        self.value = value

    def reset(self) -> None:
        pass

    def forward(self, td):
        return td.set("action", self.value.expand(td.batch_size[0], -1))


def test_the_env_receives_the_de_normalised_block():
    normalizer = ActionNormalizer(torch.tensor([0.5, -0.2]), torch.tensor([0.1, 0.3]), FRAME_SKIP)
    z = torch.linspace(-2, 2, BLOCK)
    _, envs = run_protocol(ConstantPolicy(z), num_tasks=1, action_normalizer=normalizer)
    executed = torch.as_tensor(np.stack(envs[0].actions[:FRAME_SKIP])).reshape(-1)
    expected = z * torch.tensor([0.1, 0.3]).repeat(FRAME_SKIP) + torch.tensor([0.5, -0.2]).repeat(
        FRAME_SKIP
    )
    assert torch.allclose(executed, expected)
    _, raw = run_protocol(ConstantPolicy(z), num_tasks=1)  # no statistics: the block as is
    assert torch.allclose(torch.as_tensor(np.stack(raw[0].actions[:FRAME_SKIP])).reshape(-1), z)


def dataset_of(lengths: list[int]) -> OfflineDataset:
    """Episodes of the given lengths (model steps, frame skip 5) whose state is (episode, step)."""
    episode = torch.cat([torch.full((n,), e) for e, n in enumerate(lengths)])
    step = torch.cat([torch.arange(n) for n in lengths])
    steps = TensorDict(
        {
            "episode": episode,
            "step": step,
            "state": torch.stack([episode, step], 1).float(),
            "action": torch.zeros(len(step), BLOCK),
        },
        batch_size=[len(step)],
    )
    meta = DatasetMeta(
        env="tworoom",
        image_size=4,
        frame_skip=FRAME_SKIP,
        action_dim=ACTION,
        action_low=-1.0,
        action_high=1.0,
        episode_steps=min(lengths),
        policy="test",
        seed=0,
        target_episodes=len(lengths),
        capacity=len(step),
        num_episodes=len(lengths),
        num_steps=len(step),
    )
    return OfflineDataset(steps=steps, meta=meta)


def test_dataset_tasks_take_rows_whose_goal_is_in_the_same_episode_the_offset_later():
    dataset = dataset_of([8, 3, 10, 6])  # offset 25 env steps = 5 rows; episode 1 is too short
    tasks = sample_dataset_tasks(dataset, 6, goal_offset=25, seed=42)
    assert len(tasks) == 6
    for task in tasks:
        assert task.episode != 1
        assert task.start_state.tolist() == [task.episode, task.step]
        assert task.goal_state.tolist() == [task.episode, task.step + 5]  # same episode
    rows = [(t.episode, t.step) for t in tasks]
    assert rows == sorted(rows) and len(set(rows)) == 6  # in row order, without replacement
    again = sample_dataset_tasks(dataset, 6, goal_offset=25, seed=42)
    assert [(t.episode, t.step) for t in again] == rows  # seeded
    other = sample_dataset_tasks(dataset, 6, goal_offset=25, seed=7)
    assert [(t.episode, t.step) for t in other] != rows


def test_dataset_tasks_follow_the_reference_draw_and_its_quirk():
    dataset = dataset_of([8, 3, 10, 6])  # start rows: 3 + 0 + 5 + 1 = 9
    valid = [(0, s) for s in range(3)] + [(2, s) for s in range(5)] + [(3, 0)]
    picks = np.sort(np.random.default_rng(3).choice(len(valid) - 1, 4, replace=False))
    tasks = sample_dataset_tasks(dataset, 4, goal_offset=25, seed=3)
    assert [(t.episode, t.step) for t in tasks] == [valid[i] for i in picks]
    drawn = {(t.episode, t.step) for t in sample_dataset_tasks(dataset, 8, 25, seed=0)}
    assert drawn == set(valid[:-1])  # the last start row is never drawn (eval_wm.py's n - 1)
    with pytest.raises(ValueError, match="at most 8 can be drawn"):
        sample_dataset_tasks(dataset, 9, goal_offset=25)
    with pytest.raises(ValueError, match="multiple of the dataset's frame_skip"):
        sample_dataset_tasks(dataset, 1, goal_offset=7)
