"""tcwm_rl.convert: official TD-MPC (TOLD) state dicts in and out, and the errors for ones that
do not fit (the golden fixture's state dicts, and ones written by to_tdmpc at the paper's
widths; no download)."""

import warnings
from pathlib import Path

import pytest
import torch

from tcwm_rl.convert import (
    CheckpointMismatchError,
    from_tdmpc,
    load_tdmpc_checkpoint,
    make_told_world_model,
    tdmpc_model_size,
    tdmpc_target,
    to_tdmpc,
)
from tcwm_rl.loops import TDMPCUpdater
from tcwm_rl.models.tdmpc import TDMPCModelSize, make_tdmpc_world_model
from tcwm_rl.objectives import TDMPCLoss

FIXTURE = Path(__file__).parent / "fixtures" / "tdmpc_reference" / "tdmpc.pt"
PAPER = TDMPCModelSize(latent_dim=50, enc_dim=256, mlp_dim=512, num_q=2, num_bins=0)


@pytest.fixture(scope="module")
def fx():
    return torch.load(FIXTURE, weights_only=True)


@pytest.fixture
def reference(fx):
    """The fixture's perturbed ``TDMPC.state_dict()`` (online and target differ), a copy."""
    return {
        part: {k: v.clone() for k, v in fx["perturbed"][part].items()}
        for part in ("model", "model_target")
    }


def told_loss(wm):
    with warnings.catch_warnings():  # TorchRL: target params before their SoftUpdate
        warnings.simplefilter("ignore", UserWarning)
        loss = TDMPCLoss(wm, target_encoder=True, entropy_coef=0.0, q_scale=False)
    TDMPCUpdater(loss)  # as a run builds it: its SoftUpdate copies online into target first
    return loss


def test_the_fixture_state_dict_gives_its_sizes(reference):
    size, obs_shape, action_dim = tdmpc_model_size(reference["model"])
    assert (obs_shape, action_dim) == ([5], 2)
    assert (size.latent_dim, size.enc_dim, size.mlp_dim, size.num_q, size.num_bins) == (
        8,
        16,
        16,
        2,
        0,
    )


def test_each_reference_key_lands_in_its_tolds_layer(reference):
    sd = reference["model"]
    wm = from_tdmpc(sd)
    pairs = {
        "_encoder.2.weight": wm.encoder.module[2].weight,
        "_dynamics.4.bias": wm.dynamics.module.net[4].bias,
        "_reward.0.weight": wm.reward.module.net[0].weight,
        "_pi.4.weight": wm.policy.module.net[4].weight,
        "_Q1.1.weight": wm.value.module.q1[1].weight,  # the LayerNorm
        "_Q2.5.bias": wm.value.module.q2[5].bias,
    }
    for key, ours in pairs.items():
        assert torch.equal(ours, sd[key]), key
    out = to_tdmpc(wm)
    assert out.keys() == sd.keys()
    assert all(torch.equal(out[k], sd[k]) for k in sd)


def test_the_saved_file_form_loads_model_and_target(tmp_path, reference):
    path = tmp_path / "model.pt"
    torch.save(reference, path)  # TDMPC.save: {"model": ..., "model_target": ...}
    state = load_tdmpc_checkpoint(path)
    loss = told_loss(from_tdmpc(state))
    tdmpc_target(state, loss)
    target = reference["model_target"]
    assert torch.equal(loss.target_encoder_params["2", "weight"], target["_encoder.2.weight"])
    assert torch.equal(loss.target_qnet_params["q2", "1", "bias"], target["_Q2.1.bias"])
    online = loss.world_model.encoder.module[2].weight
    assert torch.equal(online, reference["model"]["_encoder.2.weight"])
    assert not torch.equal(online, target["_encoder.2.weight"])


def test_a_bare_state_dict_file_is_its_own_target(tmp_path, reference):
    path = tmp_path / "told.pt"
    torch.save(reference["model"], path)
    state = load_tdmpc_checkpoint(path)
    assert state["model_target"] is state["model"]


def test_paper_width_state_dict_round_trips():
    torch.manual_seed(0)
    ours = make_told_world_model([24], 6, PAPER)
    for p in ours.parameters():  # away from the zero heads, so every output tests the map
        p.data.add_(0.05 * torch.randn_like(p))
    loaded = from_tdmpc({"model": to_tdmpc(ours)})
    obs, action = torch.randn(7, 24), torch.rand(7, 6) * 2 - 1
    for wm in (ours, loaded):
        wm.eval()
    z = ours.encode_obs(obs)
    torch.testing.assert_close(loaded.encode_obs(obs), z, rtol=0, atol=0)
    for call in ("next_latent", "predict_reward", "q_logits"):
        torch.testing.assert_close(
            getattr(loaded, call)(z, action), getattr(ours, call)(z, action), rtol=0, atol=0
        )
    torch.testing.assert_close(
        loaded.policy_action(z, deterministic=True), ours.policy_action(z, deterministic=True)
    )


def test_another_size_names_the_key_and_both_shapes(reference):
    wm = make_told_world_model([5], 2, TDMPCModelSize(12, 16, 16, num_q=2, num_bins=0))
    with pytest.raises(CheckpointMismatchError) as err:
        from_tdmpc(reference["model"], wm)
    assert "_encoder.2.weight: expected shape (12, 16), found (8, 16)" in str(err.value)
    assert "_dynamics.0.weight: expected shape (16, 14), found (16, 10)" in str(err.value)


def test_another_action_or_observation_dim_is_named(reference):
    size, _, _ = tdmpc_model_size(reference["model"])
    with pytest.raises(
        CheckpointMismatchError, match=r"_encoder\.0\.weight: expected shape \(16, 7\)"
    ):
        from_tdmpc(reference["model"], make_told_world_model([7], 2, size))
    with pytest.raises(CheckpointMismatchError, match=r"_pi\.4\.weight: expected shape \(3, 16\)"):
        from_tdmpc(reference["model"], make_told_world_model([5], 3, size))


def test_missing_and_extra_keys_are_named(reference):
    sd = dict(reference["model"])
    del sd["_Q2.5.bias"]
    sd["_termination.0.weight"] = torch.zeros(3, 8)
    with pytest.raises(CheckpointMismatchError) as err:
        from_tdmpc(sd)
    message = str(err.value)
    assert "missing _Q2.5.bias (expected shape (1,))" in message
    assert "extra _termination.0.weight (3, 8)" in message


def test_a_target_that_does_not_fit_is_named(reference):
    loss = told_loss(from_tdmpc(reference["model"]))
    target = dict(reference["model_target"])
    target["_Q1.0.weight"] = torch.zeros(16, 11)
    del target["_pi.0.bias"]  # unread by TD-MPC, still part of its model_target
    with pytest.raises(CheckpointMismatchError) as err:
        tdmpc_target({"model_target": target}, loss)
    message = str(err.value)
    assert "TD-MPC model_target state dict" in message
    assert "_Q1.0.weight: expected shape (16, 10), found (16, 11)" in message
    assert "missing _pi.0.bias" in message


def test_a_loss_without_a_target_encoder_is_refused(reference):
    wm = from_tdmpc(reference["model"])
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)
        loss = TDMPCLoss(wm, entropy_coef=0.0, q_scale=False)
    with pytest.raises(CheckpointMismatchError, match="target_encoder=True"):
        tdmpc_target(reference, loss)


def test_a_model_without_told_parts_is_refused(reference):
    size = TDMPCModelSize(latent_dim=8, enc_dim=16, mlp_dim=16, num_q=2)
    with pytest.raises(CheckpointMismatchError, match="encoder part is StateEncoder.*model=told"):
        from_tdmpc(reference["model"], make_tdmpc_world_model("observation", [5], 2, size))


def test_pixel_and_foreign_state_dicts_are_named():
    pixel = {
        "_encoder.1.weight": torch.zeros(32, 9, 7, 7),
        "_encoder.10.weight": torch.zeros(50, 8),
    }
    with pytest.raises(CheckpointMismatchError, match="pixel TOLD.*modality=state"):
        from_tdmpc(pixel)
    with pytest.raises(CheckpointMismatchError, match="not a TD-MPC TOLD state dict"):
        from_tdmpc({"_encoder.state.0.weight": torch.zeros(4, 5)})  # a TD-MPC2 one


def test_not_a_checkpoint_file_is_refused(tmp_path):
    with pytest.raises(FileNotFoundError, match="TDMPC.save"):
        load_tdmpc_checkpoint(tmp_path / "missing.pt")
    path = tmp_path / "list.pt"
    torch.save([torch.zeros(1)], path)
    with pytest.raises(CheckpointMismatchError, match="not a state dict"):
        load_tdmpc_checkpoint(path)
