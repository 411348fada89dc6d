"""tcwm_rl.convert: official TD-MPC2 state dicts in and out, and the errors for ones that do
not fit (state dicts of the official layout: the fixture's, and ones written by to_tdmpc2 at
the paper's widths; no download)."""

from pathlib import Path

import pytest
import torch

from tcwm_rl.convert import (
    CheckpointMismatchError,
    from_tdmpc2,
    load_tdmpc2_state_dict,
    tdmpc2_model_size,
    to_tdmpc2,
)
from tcwm_rl.models.tdmpc import TDMPCModelSize, make_tdmpc_world_model

ONE_M = TDMPCModelSize(latent_dim=128, enc_dim=256, mlp_dim=384, num_q=2)
FIVE_M = TDMPCModelSize(latent_dim=512, enc_dim=256, mlp_dim=512, num_q=5)


def outputs(wm, obs, action):
    wm.eval()
    z = wm.encode_obs(obs)
    torch.manual_seed(0)
    return [
        z,
        wm.next_latent(z, action),
        wm.reward_logits(z, action),
        wm.q_logits(z, action),
        wm.policy.module(z, deterministic=True)[0],
    ]


def legacy_layout(sd):
    """The older key layout of the released checkpoints: ``_Qs.params.<4 * layer + field>``."""
    fields = ("weight", "bias", "ln.weight", "ln.bias")
    out = {}
    for key, value in sd.items():
        for prefix, legacy in (
            ("_Qs.params.", "_Qs.params."),
            ("_target_Qs_params.", "_target_Qs.params."),
        ):
            if key.startswith(prefix):
                layer, field = key[len(prefix) :].split(".", 1)
                out[f"{legacy}{4 * int(layer) + fields.index(field)}"] = value
                break
        else:
            if not key.startswith("_detach_Qs_params."):
                out[key] = value
    return out


def test_the_fixture_state_dict_gives_its_sizes(tdmpc2_reference):
    size, obs_shape, action_dim, episodic = tdmpc2_model_size(
        tdmpc2_reference("q5")["init"]["state_dict"]
    )
    assert (obs_shape, action_dim, episodic) == ([5], 1, False)
    assert (size.latent_dim, size.enc_dim, size.mlp_dim, size.num_q, size.num_bins) == (
        32,
        64,
        64,
        5,
        101,
    )


@pytest.mark.parametrize("layout", ["current", "legacy"])
def test_paper_width_state_dict_round_trips_through_file(tmp_path, layout):
    torch.manual_seed(0)
    ours = make_tdmpc_world_model("observation", [24], 6, ONE_M)
    for p in ours.parameters():  # away from the zero heads, so every output tests the map
        p.data.add_(0.05 * torch.randn_like(p))
    sd = to_tdmpc2(ours)
    path = tmp_path / "walker-walk-1.pt"
    torch.save({"model": sd if layout == "current" else legacy_layout(sd)}, path)
    loaded = from_tdmpc2(load_tdmpc2_state_dict(path))
    obs, action = torch.randn(7, 24), torch.rand(7, 6) * 2 - 1
    for a, b in zip(outputs(ours, obs, action), outputs(loaded, obs, action), strict=True):
        torch.testing.assert_close(a, b)


def test_pixel_model_round_trips():
    torch.manual_seed(0)
    size = TDMPCModelSize(latent_dim=512, enc_dim=256, mlp_dim=64, num_q=2)
    ours = make_tdmpc_world_model("pixels", [9, 64, 64], 1, size)
    sd = to_tdmpc2(ours)
    assert sd["_encoder.rgb.2.weight"].shape == (32, 9, 7, 7)
    assert sd["_encoder.rgb.8.weight"].shape == (32, 32, 3, 3)
    loaded = from_tdmpc2(sd)
    frames = torch.randint(0, 256, (2, 9, 64, 64), dtype=torch.uint8)
    ours.eval(), loaded.eval()
    torch.manual_seed(3)
    a = ours.encode_obs(frames)
    torch.manual_seed(3)  # the reference shifts in eval mode too: the same draw
    torch.testing.assert_close(a, loaded.encode_obs(frames))


def test_another_size_names_the_key_and_both_shapes():
    sd = to_tdmpc2(make_tdmpc_world_model("observation", [24], 6, ONE_M))
    target = make_tdmpc_world_model("observation", [24], 6, FIVE_M)
    with pytest.raises(CheckpointMismatchError) as err:
        from_tdmpc2(sd, target)
    message = str(err.value)
    assert "_encoder.state.1.weight: expected shape (512, 256), found (128, 256)" in message
    assert "_Qs.params.0.weight: expected shape (5, 512, 518), found (2, 384, 134)" in message


def test_another_action_or_observation_dim_is_named():
    sd = to_tdmpc2(make_tdmpc_world_model("observation", [24], 6, ONE_M))
    with pytest.raises(
        CheckpointMismatchError,
        match=r"_dynamics\.0\.weight: expected shape \(384, 129\), found \(384, 134\)",
    ):
        from_tdmpc2(sd, make_tdmpc_world_model("observation", [24], 1, ONE_M))
    with pytest.raises(
        CheckpointMismatchError,
        match=r"_encoder\.state\.0\.weight: expected shape \(256, 17\), found \(256, 24\)",
    ):
        from_tdmpc2(sd, make_tdmpc_world_model("observation", [17], 6, ONE_M))


def test_missing_extra_and_multitask_keys_are_named(tdmpc2_reference):
    sd = dict(tdmpc2_reference("q2")["init"]["state_dict"])
    del sd["_reward.2.bias"]
    sd["_termination.0.weight"] = torch.zeros(64, 32)
    with pytest.raises(CheckpointMismatchError) as err:
        from_tdmpc2(sd, from_tdmpc2(tdmpc2_reference("q2")["init"]["state_dict"]))
    assert "missing _reward.2.bias (expected shape (101,))" in str(err.value)
    assert "extra _termination.0.weight (64, 32)" in str(err.value)
    multitask = dict(tdmpc2_reference("q2")["init"]["state_dict"])
    multitask["_task_emb.weight"] = torch.zeros(30, 96)
    with pytest.raises(
        CheckpointMismatchError, match=r"_task_emb\.weight: a multi-task .*30 tasks"
    ):
        from_tdmpc2(multitask)


def test_not_a_checkpoint_file_is_refused(tmp_path):
    with pytest.raises(FileNotFoundError, match="no file"):
        load_tdmpc2_state_dict(tmp_path / "missing.pt")
    path = tmp_path / "list.pt"
    torch.save([1, 2], path)
    with pytest.raises(
        CheckpointMismatchError, match="holds a list, not a state dict .give an official TD-MPC2"
    ):
        load_tdmpc2_state_dict(path)
    code = tmp_path / "code.pt"  # a pickle of an arbitrary object is never executed
    torch.save({"model": {"x": Path("a")}}, code)
    with pytest.raises(CheckpointMismatchError, match="not loadable as tensors"):
        load_tdmpc2_state_dict(code)
