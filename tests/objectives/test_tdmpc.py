import copy

import pytest
import torch
from torchrl.objectives import SoftUpdate

from tcwm_rl.loops import NonFiniteLossError, TDMPCUpdater
from tcwm_rl.models.tdmpc import make_tdmpc_world_model
from tcwm_rl.objectives import TDMPCLoss

TERMS = ("loss_consistency", "loss_reward", "loss_value", "loss_policy")


def test_loss_returns_weighted_terms_and_diagnostics(tiny_wm, slice_batch):
    out = TDMPCLoss(tiny_wm)(slice_batch)
    for key in TERMS:
        assert out[key].shape == () and torch.isfinite(out[key])
        assert out[key].requires_grad
    assert not out["td_target"].requires_grad and not out["consistency"].requires_grad
    assert torch.allclose(out["loss_consistency"], 20.0 * out["consistency"])


@pytest.mark.parametrize("term", TERMS[:3])
def test_each_model_loss_term_falls_on_a_fixed_batch(tiny_wm, slice_batch, term):
    torch.manual_seed(0)
    loss = TDMPCLoss(tiny_wm)
    updater = TDMPCUpdater(loss, lr=3e-3)
    loss.eval()  # no dropout, no running-scale updates: the objective is fixed
    with torch.no_grad():
        before = loss(slice_batch)[term].item()
    for _ in range(60):
        updater.step(slice_batch)
    loss.eval()
    with torch.no_grad():
        after = loss(slice_batch)[term].item()
    assert after < before, f"{term}: {before} -> {after}"


def test_policy_loss_falls_against_a_fixed_model(tiny_wm, slice_batch_of):
    torch.manual_seed(0)
    slice_batch = slice_batch_of(batch=64, action_reward=True)
    initial_policy = copy.deepcopy(tiny_wm.policy.state_dict())
    loss = TDMPCLoss(tiny_wm)
    updater = TDMPCUpdater(loss, lr=3e-3)
    for _ in range(150):  # give Q some shape first (its head starts at exactly 0)
        updater.step(slice_batch)
    loss.eval()
    tiny_wm.policy.load_state_dict(initial_policy)  # the policy alone starts again from scratch

    def policy_loss() -> float:  # same noise draws before and after
        torch.manual_seed(123)
        with torch.no_grad():
            return loss(slice_batch)["loss_policy"].item()

    def distance_to_best_action() -> float:
        z = tiny_wm.encode_obs(slice_batch["observation"])
        return (tiny_wm.policy_action(z, deterministic=True) - 0.5).abs().mean().item()

    before, distance_before = policy_loss(), distance_to_best_action()
    optim = torch.optim.Adam(tiny_wm.policy.parameters(), lr=3e-3)
    for _ in range(60):
        optim.zero_grad()
        loss(slice_batch)["loss_policy"].backward()
        optim.step()
    after = policy_loss()
    assert after < before, f"loss_policy: {before} -> {after}"
    assert distance_to_best_action() < distance_before / 2  # towards the rewarded action


def graph_leaves(tensor: torch.Tensor) -> list[torch.Tensor]:
    """The leaf tensors whose gradients a backward from ``tensor`` would compute."""
    leaves, seen, stack = [], set(), [tensor.grad_fn]
    while stack:
        node = stack.pop()
        if node is None or node in seen:
            continue
        seen.add(node)
        if hasattr(node, "variable"):  # AccumulateGrad
            leaves.append(node.variable)
        stack.extend(next_fn for next_fn, _ in node.next_functions)
    return leaves


def test_policy_gradient_reaches_only_the_policy(tiny_wm, slice_batch):
    loss = TDMPCLoss(tiny_wm)
    policy_loss = loss(slice_batch)["loss_policy"]
    policy_ids = {id(p) for p in tiny_wm.policy.parameters()}
    # no weight gradients of the Q-net (not even of throwaway copies) are computed
    assert {id(leaf) for leaf in graph_leaves(policy_loss)} <= policy_ids
    policy_loss.backward()
    for name, p in loss.named_parameters():
        if id(p) in policy_ids:
            assert p.grad is not None and p.grad.abs().sum() > 0, name
        else:
            assert p.grad is None or p.grad.abs().sum() == 0, name


def test_model_terms_do_not_train_the_policy_or_the_targets(tiny_wm, slice_batch):
    loss = TDMPCLoss(tiny_wm)
    out = loss(slice_batch)
    (out["loss_consistency"] + out["loss_reward"] + out["loss_value"]).backward()
    assert all(p.grad is None for p in tiny_wm.policy.parameters())
    assert all(not t.requires_grad for t in loss.target_qnet_params.values(True, True))
    assert any(p.grad is not None for p in tiny_wm.encoder.parameters())


def test_soft_update_moves_target_q_towards_online(tiny_wm, slice_batch):
    loss = TDMPCLoss(tiny_wm)
    updater = SoftUpdate(loss, tau=0.5)
    with torch.no_grad():
        for p in loss.qnet_params.values(True, True):
            p.add_(1.0)
    before = [t.clone() for t in loss.target_qnet_params.values(True, True)]
    updater.step()
    for b, t, p in zip(
        before,
        loss.target_qnet_params.values(True, True),
        loss.qnet_params.values(True, True),
        strict=False,
    ):
        assert torch.allclose(t, 0.5 * b + 0.5 * p)


def test_terminated_steps_drop_the_bootstrap(tiny_wm, slice_batch_of):
    with torch.no_grad():  # make Q predict a large constant so bootstrapping is visible
        tiny_wm.value.module.net[-1].bias[..., -1] = 50.0
    loss = TDMPCLoss(tiny_wm, discount=0.99)  # target Q-nets are copied from here
    batch = slice_batch_of()
    live = loss(batch)["td_target"]
    batch.set(("next", "terminated"), torch.ones_like(batch["next", "terminated"]))
    dead = loss(batch)["td_target"]
    assert torch.allclose(dead, batch["next", "reward"].mean(), atol=1e-5)
    assert live > dead + 1.0


def test_set_keys_renames_reward_and_action(tiny_wm, slice_batch):
    loss = TDMPCLoss(tiny_wm)
    loss.set_keys(reward=("next", "my_reward"))
    slice_batch.rename_key_(("next", "reward"), ("next", "my_reward"))
    assert torch.isfinite(loss(slice_batch)["loss_reward"])
    assert ("next", "my_reward") in loss.in_keys


def test_loss_rejects_flat_batches(tiny_wm, slice_batch):
    with pytest.raises(ValueError, match=r"batch_size \[B, T\]"):
        TDMPCLoss(tiny_wm)(slice_batch.reshape(-1))


def test_nan_loss_stops_with_a_message(tiny_wm, slice_batch):
    updater = TDMPCUpdater(TDMPCLoss(tiny_wm))
    slice_batch["next", "reward"][0, 0] = float("nan")
    with pytest.raises(NonFiniteLossError, match="loss_value became nan|loss_reward became nan"):
        updater.step(slice_batch)


def test_episodic_model_learns_its_termination_head(slice_batch_of, tiny_size):
    """episodic=True: a termination head whose BCE on the rolled-out next latents is a loss
    term (unweighted over the horizon, as the reference's) and falls with training."""
    torch.manual_seed(0)
    wm = make_tdmpc_world_model("observation", [5], 2, tiny_size, episodic=True)
    batch = slice_batch_of()
    ended = batch["next", "observation"][..., :1] > 0.5  # a learnable function of the state
    batch.set(("next", "terminated"), ended)
    loss = TDMPCLoss(wm, termination_coef=1.0)
    out, latents = loss.model_terms(batch)
    logits = wm.termination_logit(latents[1:])  # [T, B, 1], the rolled-out next latents
    expected = torch.nn.functional.binary_cross_entropy_with_logits(
        logits, ended.transpose(0, 1).float()
    )
    assert torch.allclose(out["loss_termination"], expected, atol=1e-6)
    updater = TDMPCUpdater(loss)
    first = updater.step(batch)["termination_bce"]
    for _ in range(60):
        last = updater.step(batch)["termination_bce"]
    assert last < 0.8 * first
