"""TD-MPC's (TOLD's) settings of TDMPCLoss and TDMPCUpdater, each against its definition."""

import pytest
import torch
from tensordict import TensorDict

from tcwm_rl.loops import TDMPCUpdater
from tcwm_rl.models import TDMPCModelSize, make_told_world_model
from tcwm_rl.models.told import told_dynamics, told_value
from tcwm_rl.modules import ScalarValue, make_codec
from tcwm_rl.objectives import TDMPCLoss

SIZE = TDMPCModelSize(latent_dim=8, enc_dim=16, mlp_dim=16, num_q=2, num_bins=0)
TOLD = dict(
    target_encoder=True,
    loss_clamp=1e4,
    value_member_reduction="sum",
    q_scale=False,
    policy_q="min",
    policy_horizon_reduction="sum",
    entropy_coef=0.0,
    consistency_coef=2.0,
    reward_coef=0.5,
    value_coef=0.1,
)


def told_model(obs_dim=3, action_dim=2):
    torch.manual_seed(0)
    wm = make_told_world_model([obs_dim], action_dim, SIZE)
    for p in [*wm.reward.parameters(), *wm.value.parameters()]:  # off their zero init
        torch.nn.init.normal_(p, std=0.2)
    return wm


def batch(b=6, t=3, obs_dim=3, action_dim=2, seed=1):
    g = torch.Generator().manual_seed(seed)
    return TensorDict(
        {
            "observation": torch.randn(b, t, obs_dim, generator=g),
            "action": torch.rand(b, t, action_dim, generator=g) * 2 - 1,
            "next": {
                "observation": torch.randn(b, t, obs_dim, generator=g),
                "reward": torch.rand(b, t, 1, generator=g),
                "terminated": torch.zeros(b, t, 1, dtype=torch.bool),
            },
        },
        [b, t],
    )


def test_scalar_codec_is_squared_error_and_num_bins_picks_it():
    codec = make_codec(0)
    assert isinstance(codec, ScalarValue) and codec.decode(torch.tensor([[1.5]])).item() == 1.5
    assert codec.loss(torch.tensor([[3.0]]), torch.tensor([[1.0]])).item() == 4.0
    assert make_codec(101).num_bins == 101
    with pytest.raises(ValueError, match="num_bins must be 0"):
        make_codec(1)


def test_told_parts_are_the_reference_layers():
    wm = told_model()
    assert not any(isinstance(m, torch.nn.LayerNorm) for m in wm.encoder.modules())  # no norm
    q = wm.value.module
    assert [type(m).__name__ for m in q.q1] == [
        "Linear", "LayerNorm", "Tanh", "Linear", "ELU", "Linear"
    ]  # fmt: skip
    fresh = told_value(2, SIZE)
    assert fresh.q1[-1].weight.abs().sum() == 0 and fresh.q2[-1].bias.abs().sum() == 0
    w = told_dynamics(2, SIZE).net[0].weight  # orthogonal: columns orthonormal (16 x 10)
    assert torch.allclose(w.T @ w, torch.eye(10), atol=1e-5)
    with pytest.raises(ValueError, match="two scalar Q-nets"):
        told_value(2, TDMPCModelSize(latent_dim=8, enc_dim=16, mlp_dim=16, num_q=5, num_bins=0))


def test_consistency_targets_the_ema_encoder_and_the_value_sums_both_q_nets():
    wm = told_model()
    loss = TDMPCLoss(wm, **TOLD)
    td = batch()
    torch.manual_seed(3)
    base, _ = loss.model_terms(td.clone())
    loss.target_encoder_params.apply(lambda p: p.data.add_(0.5))  # a target unlike the online
    torch.manual_seed(3)
    moved, _ = loss.model_terms(td.clone())
    assert moved["consistency"] > base["consistency"] + 1e-3
    assert torch.equal(moved["value_ce"], base["value_ce"])  # the TD target reads the online one
    mean = TDMPCLoss(told_model(), **{**TOLD, "value_member_reduction": "mean"})
    torch.manual_seed(3)
    halved, _ = mean.model_terms(td.clone())
    assert halved["value_ce"].item() == pytest.approx(base["value_ce"].item() / 2, rel=1e-5)


def test_reward_term_is_the_rho_weighted_squared_error_over_the_horizon():
    wm = told_model()
    loss = TDMPCLoss(wm, **TOLD)
    td = batch()
    terms, zs = loss.model_terms(td.clone())
    action = td["action"].transpose(0, 1)
    reward = td["next", "reward"].transpose(0, 1)
    error = (wm.reward_logits(zs[:-1], action) - reward).pow(2).squeeze(-1)  # [T, B]
    expected = sum(0.5**t * error[t] for t in range(3)).mean() / 3
    assert terms["reward_ce"].item() == pytest.approx(expected.item(), rel=1e-5)
    assert terms["loss_reward"].item() == pytest.approx(0.5 * expected.item(), rel=1e-5)


def test_priority_weights_weigh_each_slice_and_the_td_error_is_written():
    loss = TDMPCLoss(told_model(), **TOLD)
    td = batch()
    torch.manual_seed(3)
    plain, _ = loss.model_terms(td.clone())
    ones = td.clone().set("priority_weight", torch.ones(6, 3))
    torch.manual_seed(3)
    same, _ = loss.model_terms(ones)
    assert same["value_ce"].item() == pytest.approx(plain["value_ce"].item(), rel=1e-6)
    assert ones["td_error"].shape == (6, 3) and (ones["td_error"] > 0).all()
    assert torch.equal(ones["td_error"][:, 0], ones["td_error"][:, 2])  # one per slice
    half = td.clone().set("priority_weight", torch.full((6, 3), 0.5))
    torch.manual_seed(3)
    halved, _ = loss.model_terms(half)
    assert halved["consistency"].item() == pytest.approx(plain["consistency"].item() / 2, rel=1e-5)
    assert "td_error" not in td.clone()  # uniform samples get none


def test_loss_clamp_bounds_each_slice_sum():
    td = batch()
    td["next", "reward"] = td["next", "reward"] * 1e4  # squared errors far above the clamp
    loss = TDMPCLoss(told_model(), **{**TOLD, "loss_clamp": 10.0})
    terms, _ = loss.model_terms(td)
    assert terms["reward_ce"].item() == pytest.approx(10.0 / 3, rel=1e-6)


def test_policy_term_is_minus_the_sum_of_rho_weighted_min_q():
    wm = told_model()
    loss = TDMPCLoss(wm, **TOLD)
    latents = torch.randn(4, 5, 8)
    torch.manual_seed(7)
    out = loss.policy_terms(latents)
    torch.manual_seed(7)
    q = wm.value.module(latents, wm.policy_action(latents)).min(-2).values  # [T + 1, B, 1]
    expected = -sum(0.5**t * q[t].mean() for t in range(4))
    assert out["loss_policy"].item() == pytest.approx(expected.item(), rel=1e-5)
    assert "entropy" not in out


def _max_diff(a: TensorDict, b: TensorDict) -> float:
    return max(
        float((x - y).abs().max())
        for x, y in zip(a.values(True, True), b.values(True, True), strict=True)
    )


def test_target_networks_move_by_tau_every_second_update():
    wm = told_model()
    loss = TDMPCLoss(wm, **TOLD)
    updater = TDMPCUpdater(loss, lr=1e-3, enc_lr_scale=1.0, grad_clip=10.0, tau=0.01,
                           policy_eps=1e-8, target_update_every=2)  # fmt: skip
    before = loss.target_encoder_params.clone()
    q_before = loss.target_qnet_params.clone()
    updater.step(batch(seed=2))
    online = loss.encoder_params.detach()
    expected = before.apply(lambda t, o: t + 0.01 * (o - t), online)
    assert _max_diff(loss.target_encoder_params, expected) < 1e-7
    assert _max_diff(loss.target_qnet_params, q_before) > 0
    after_first = loss.target_encoder_params.clone()
    updater.step(batch(seed=3))  # update 1: no target update
    assert _max_diff(loss.target_encoder_params, after_first) == 0
    updater.step(batch(seed=4))
    assert _max_diff(loss.target_encoder_params, after_first) > 0
    with pytest.raises(ValueError, match="target_update_every"):
        TDMPCUpdater(TDMPCLoss(told_model(), **TOLD), target_update_every=0)
