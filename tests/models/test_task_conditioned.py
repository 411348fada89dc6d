"""The task-conditioned (multi-task) TD-MPC2 model, loss and planner at tiny widths: the task's
embedding row reaches every part, gets gradients from its own samples only, unused action dims
are masked as the reference masks them, and the discount can be one per task."""

import math

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModuleBase

from tcwm_rl.models.tdmpc import TDMPCModelSize, make_tdmpc_world_model
from tcwm_rl.modules import TanhGaussianPolicy
from tcwm_rl.modules.task import TaskEmbedding
from tcwm_rl.objectives import TDMPCLoss
from tcwm_rl.planners import LatentMPC, RewardValueCost

SIZE = TDMPCModelSize(latent_dim=16, enc_dim=16, mlp_dim=16, num_q=2, q_dropout=0.0, task_dim=4)
OBS, ACT, TASKS = 5, 3, 3
ACTION_DIMS = [1, 3, 2]


def model(seed=0):
    torch.manual_seed(seed)
    wm = make_tdmpc_world_model(
        "observation", [OBS], ACT, SIZE, num_tasks=TASKS, action_dims=ACTION_DIMS
    )
    for p in wm.parameters():  # away from the zero heads, so every output depends on its input
        p.data.add_(0.1 * torch.randn_like(p))
    return wm


def batch(tasks, seed=1, horizon=3):
    """Slices ``[B, T]`` with each slice's task (``"task"`` ``[B, T, 1]``)."""
    g = torch.Generator().manual_seed(seed)
    b = len(tasks)
    task = torch.tensor(tasks).view(b, 1, 1).expand(b, horizon, 1).clone()
    return TensorDict(
        {
            "observation": torch.randn(b, horizon, OBS, generator=g),
            "action": torch.rand(b, horizon, ACT, generator=g) * 2 - 1,
            "task": task,
            "next": {
                "observation": torch.randn(b, horizon, OBS, generator=g),
                "reward": torch.randn(b, horizon, 1, generator=g),
                "terminated": torch.zeros(b, horizon, 1, dtype=torch.bool),
            },
        },
        batch_size=[b, horizon],
    )


def test_a_single_task_size_builds_todays_model():
    single = make_tdmpc_world_model("observation", [OBS], ACT, TDMPCModelSize(16, 16, 16))
    assert not single.task_conditioned and single.action_masks is None
    assert not [k for k in single.state_dict() if "task" in k or "mask" in k]
    with pytest.raises(ValueError, match="a task was given to a single-task model"):
        single.encode_obs(torch.randn(2, OBS), task=torch.zeros(2, 1, dtype=torch.long))


def test_each_part_reads_its_tasks_row_and_needs_a_task():
    wm = model().eval()
    obs, action = torch.randn(4, OBS), torch.rand(4, ACT) * 2 - 1
    same, other = torch.zeros(4, 1, dtype=torch.long), torch.ones(4, 1, dtype=torch.long)
    z = wm.encode_obs(obs, task=same)
    assert not torch.allclose(z, wm.encode_obs(obs, task=other))
    for call in (
        lambda t: wm.next_latent(z, action, t),
        lambda t: wm.reward_logits(z, action, t),
        lambda t: wm.q_logits(z, action, t),
        lambda t: wm.policy_action(z, deterministic=True, task=t),
    ):
        torch.testing.assert_close(call(same), call(same))
        assert not torch.allclose(call(same), call(torch.full_like(same, 2)))
    with pytest.raises(ValueError, match=r"needs task indices \[\.\.\., 1\].*got task=None"):
        wm.next_latent(z, action)
    with pytest.raises(ValueError, match=r"reads task indices \[\.\.\., 1\]"):
        wm.encode_obs(obs, task=torch.zeros(4, dtype=torch.long))
    td = wm.step(wm.encode(TensorDict({"observation": obs, "action": action, "task": same}, [4])))
    torch.testing.assert_close(td["latent"], z)
    torch.testing.assert_close(td["next", "latent"], wm.next_latent(z, action, same))


def test_a_task_broadcasts_over_leading_dims_as_per_sample_tasks():
    wm = model().eval()
    z = torch.randn(2, 5, 16).softmax(-1)
    actions = torch.rand(2, 5, 3, ACT) * 2 - 1
    task = torch.tensor([[[0]], [[2]]])  # [2, 1, 1]: one per env, over 5 candidates
    rolled = wm.rollout(z, actions, task=task)
    per_sample = wm.rollout(z, actions, task=task.expand(2, 5, 1))
    torch.testing.assert_close(rolled, per_sample)


def test_masked_policy_is_the_references_masked_gaussian():
    policy = TanhGaussianPolicy(4, 3, [8])
    latent, mask = torch.randn(5, 4), torch.tensor([1.0, 1.0, 0.0])
    torch.manual_seed(3)
    action, mean, log_std, log_prob, gaussian = policy(latent, action_mask=mask)
    torch.manual_seed(3)
    raw_mean, raw_log_std = policy.net(latent).chunk(2, -1)
    log_std_ref = (-10 + 6 * (torch.tanh(raw_log_std) + 1)) * mask
    eps = torch.randn_like(raw_mean) * mask  # the reference's world_model.pi, multitask branch
    gaussian_ref = (-0.5 * eps.pow(2) - log_std_ref - 0.5 * math.log(2 * math.pi)).sum(-1, True)
    action_ref = torch.tanh(raw_mean * mask + eps * log_std_ref.exp())
    log_prob_ref = gaussian_ref - torch.log(torch.relu(1 - action_ref.pow(2)) + 1e-6).sum(-1, True)
    assert (action[:, 2] == 0).all() and (mean[:, 2] == 0).all() and (log_std[:, 2] == 0).all()
    for ours, ref in ((action, action_ref), (gaussian, gaussian_ref), (log_prob, log_prob_ref)):
        torch.testing.assert_close(ours, ref)


def test_a_tasks_embedding_gets_gradients_from_its_own_samples_only():
    def grads(td):
        wm = model()
        loss = TDMPCLoss(wm, discount=0.9, q_scale=False)  # the Q scale spans the batch
        torch.manual_seed(0)
        terms, latents = loss.model_terms(td)
        policy = loss.policy_terms(latents, loss.slice_task(td))
        (
            sum(v for k, v in terms.items() if k.startswith("loss_")) + policy["loss_policy"]
        ).backward()
        return wm.task_embedding.embedding.weight.grad.clone()

    td = batch([0, 1, 0, 1])
    base = grads(td)
    assert base[0].abs().sum() > 0 and base[1].abs().sum() > 0
    assert (base[2] == 0).all()  # no sample of task 2
    changed = td.clone()
    changed["observation"][1::2] += 1.0  # task 1's slices only
    changed["next", "reward"][1::2] *= 3.0
    after = grads(changed)
    # task 0's row does not move when task 1's slices change; task 1's does
    torch.testing.assert_close(after[0], base[0])
    assert not torch.allclose(after[1], base[1])


def test_per_task_discount_and_masked_policy_in_the_loss():
    td = batch([1, 1, 1])
    torch.manual_seed(0)
    per_task, _ = TDMPCLoss(model(), discount=torch.tensor([0.9, 0.5, 0.7])).model_terms(td)
    torch.manual_seed(0)
    single, _ = TDMPCLoss(model(), discount=0.5).model_terms(td)
    torch.testing.assert_close(per_task["td_target"], single["td_target"])
    torch.manual_seed(0)
    other, _ = TDMPCLoss(model(), discount=0.9).model_terms(td)
    assert not torch.allclose(other["td_target"], single["td_target"])
    with pytest.raises(ValueError, match=r"one discount in \(0, 1\] per task"):
        TDMPCLoss(model(), discount=torch.tensor([0.9, 0.5]))

    wm = model()
    loss = TDMPCLoss(wm, discount=0.9)
    latents = torch.randn(4, 2, 16).softmax(-1)
    task = torch.tensor([[0], [2]])
    torch.manual_seed(5)
    out = loss.policy_terms(latents, task)
    torch.manual_seed(5)
    _, _, _, log_prob, gaussian = wm.policy_outputs(latents, task=task)
    dims = torch.tensor([[1.0], [2.0]])  # the tasks' action dims, not the model's 3
    expected = (-log_prob * gaussian * dims / (log_prob + 1e-8)).mean()
    torch.testing.assert_close(out["scaled_entropy"], expected)


class Recording(TensorDictModuleBase):
    """A cost that records the candidates it scores."""

    def __init__(self, cost):
        super().__init__()
        self.cost, self.in_keys, self.out_keys, self.seen = cost, cost.in_keys, ["cost"], []

    def forward(self, td):
        self.seen.append(td["action"].clone())
        return self.cost(td)


@pytest.mark.parametrize("explore", [True, False])
def test_planner_masks_candidates_and_action_to_the_tasks_dims(explore):
    from torchrl.envs.utils import ExplorationType, set_exploration_type

    wm = model()
    cost = Recording(RewardValueCost(wm, discount=0.9))
    planner = LatentMPC(wm, cost, ACT, num_samples=16, num_elites=4, iterations=2,
                        num_policy_samples=4, horizon=2)  # fmt: skip
    assert "task" in planner.in_keys and "task" in planner.context_keys
    td = TensorDict(
        {"observation": torch.randn(2, OBS), "task": torch.tensor([[0], [2]])}, batch_size=[2]
    )
    mode = ExplorationType.RANDOM if explore else ExplorationType.DETERMINISTIC
    with set_exploration_type(mode):
        action = planner(td)["action"]
    for candidates in cost.seen:  # [B, S, T, A]
        assert (candidates[0, ..., 1:] == 0).all() and (candidates[1, ..., 2] == 0).all()
        assert (candidates[1, ..., :2] != 0).any()
    assert (action[0, 1:] == 0).all() and action[1, 2] == 0 and (action[1, :2] != 0).all()
    assert (planner.warm_start_mean[0, :, 1:] == 0).all()
    with pytest.raises(KeyError):
        planner(TensorDict({"observation": torch.randn(2, OBS)}, batch_size=[2]))


def test_cost_with_a_per_task_discount_is_the_tasks_discount():
    wm = model().eval()
    td = TensorDict(
        {
            "latent": torch.randn(2, 6, 4, 16).softmax(-1),
            "action": torch.rand(2, 6, 3, ACT) * 2 - 1,
            "task": torch.tensor([1, 2]).view(2, 1, 1).expand(2, 6, 1),
        },
        batch_size=[2, 6],
    )
    torch.manual_seed(0)
    per_task = RewardValueCost(wm, torch.tensor([0.99, 0.5, 0.8]))(td.clone())["cost"]
    for i, gamma in ((0, 0.5), (1, 0.8)):
        torch.manual_seed(0)
        single = RewardValueCost(wm, gamma)(td.clone())["cost"]
        torch.testing.assert_close(per_task[i], single[i])
    with pytest.raises(ValueError, match=r"one per task .*num_tasks=3"):
        RewardValueCost(wm, torch.tensor([0.9]))


def test_builder_and_embedding_errors_name_the_arguments():
    with pytest.raises(ValueError, match="needs size.task_dim > 0 and num_tasks > 0"):
        make_tdmpc_world_model("observation", [OBS], ACT, SIZE)
    with pytest.raises(ValueError, match=r"action_dims must give 3 sizes in \[1, action_dim=3\]"):
        make_tdmpc_world_model("observation", [OBS], ACT, SIZE, num_tasks=3, action_dims=[1, 4, 2])
    with pytest.raises(ValueError, match="embeds the task into a state vector"):
        make_tdmpc_world_model("pixels", [3, 64, 64], ACT, SIZE, num_tasks=3)
    with pytest.raises(ValueError, match="num_tasks >= 1 and task_dim >= 1"):
        TaskEmbedding(0, 4)
