"""Multi-task TD-MPC2 state dicts (mt30 / mt80 layout) into a task-conditioned model.

The state dicts are built here key by key from the reference's module structure
(``common/world_model.py: WorldModel.__init__`` with ``multitask``, ``common/layers.py: mlp,
enc, Ensemble``; no download, the reference is not installed), and our forward with task ``t``
is checked against the reference's forward computed by hand from those tensors with the
embedding row ``t`` concatenated."""

import pytest
import torch
from torch.nn import functional as F

from tcwm_rl.convert import CheckpointMismatchError, from_tdmpc2, to_tdmpc2
from tcwm_rl.convert.tdmpc2 import tdmpc2_model_size, tdmpc2_num_tasks
from tcwm_rl.models.tdmpc import TDMPCModelSize, make_tdmpc_world_model

LATENT, ENC, MLP, BINS, NUM_Q, SIMNORM = 16, 24, 32, 101, 2, 8


def _mlp(sd, prefix, dims, normed_last, members=None):
    """The reference's ``mlp(dims[0], dims[1:-1], dims[-1])``: NormedLinear layers (Linear,
    LayerNorm ``ln``) and a plain Linear last unless ``normed_last`` (an ``act``)."""
    lead = () if members is None else (members,)
    for i, (d_in, d_out) in enumerate(zip(dims[:-1], dims[1:], strict=False)):
        sd[f"{prefix}.{i}.weight"] = 0.2 * torch.randn(*lead, d_out, d_in)
        sd[f"{prefix}.{i}.bias"] = 0.1 * torch.randn(*lead, d_out)
        if i < len(dims) - 2 or normed_last:
            sd[f"{prefix}.{i}.ln.weight"] = 1 + 0.1 * torch.randn(*lead, d_out)
            sd[f"{prefix}.{i}.ln.bias"] = 0.1 * torch.randn(*lead, d_out)


def reference_state_dict(num_tasks, task_dim, obs_dim, action_dims, seed=0):
    """A multi-task ``WorldModel.state_dict()``: observations padded to ``obs_dim``, actions to
    ``max(action_dims)``, ``_action_masks`` from ``action_dims``."""
    torch.manual_seed(seed)
    action_dim = max(action_dims)
    sd = {"_task_emb.weight": 0.1 * torch.randn(num_tasks, task_dim)}
    sd["_action_masks"] = (torch.arange(action_dim) < torch.tensor(action_dims)[:, None]).float()
    _mlp(sd, "_encoder.state", [obs_dim + task_dim, ENC, LATENT], normed_last=True)
    za = LATENT + action_dim + task_dim
    _mlp(sd, "_dynamics", [za, MLP, MLP, LATENT], normed_last=True)
    _mlp(sd, "_reward", [za, MLP, MLP, BINS], normed_last=False)
    _mlp(sd, "_pi", [LATENT + task_dim, MLP, MLP, 2 * action_dim], normed_last=False)
    q = {}
    _mlp(q, "q", [za, MLP, MLP, BINS], normed_last=False, members=NUM_Q)
    for key, value in q.items():
        field = key[len("q.") :]
        sd[f"_Qs.params.{field}"] = value
        sd[f"_detach_Qs_params.{field}"] = value
        sd[f"_target_Qs_params.{field}"] = value.clone()
    sd["log_std_min"], sd["log_std_dif"] = torch.tensor(-10.0), torch.tensor(12.0)
    return sd


def _forward(sd, prefix, x, act_last=None, member=None):
    """The reference's ``mlp`` forward: ``NormedLinear`` = Linear -> LayerNorm -> Mish (the
    last one's ``act`` when given), a plain Linear last otherwise."""
    i = 0
    while f"{prefix}.{i}.weight" in sd:
        w, b = sd[f"{prefix}.{i}.weight"], sd[f"{prefix}.{i}.bias"]
        ln_w, ln_b = sd.get(f"{prefix}.{i}.ln.weight"), sd.get(f"{prefix}.{i}.ln.bias")
        if member is not None:
            w, b = w[member], b[member]
            ln_w, ln_b = (None, None) if ln_w is None else (ln_w[member], ln_b[member])
        x = x @ w.T + b
        last = f"{prefix}.{i + 1}.weight" not in sd
        if ln_w is not None:
            x = F.layer_norm(x, x.shape[-1:], ln_w, ln_b)
            x = act_last(x) if last and act_last is not None else F.mish(x)
        i += 1
    return x


def _simnorm(x):
    return F.softmax(x.unflatten(-1, (-1, SIMNORM)), dim=-1).flatten(-2)


def test_from_tdmpc2_builds_a_task_conditioned_model_of_the_checkpoint():
    sd = reference_state_dict(5, 4, obs_dim=7, action_dims=[2, 3, 1, 3, 2])
    size, obs_shape, action_dim, episodic = tdmpc2_model_size(sd)
    assert (size.task_dim, obs_shape, action_dim, episodic) == (4, [7], 3, False)
    assert tdmpc2_num_tasks(sd) == 5
    wm = from_tdmpc2(sd, q_dropout=0.0)
    assert wm.task_conditioned and wm.task_embedding.num_tasks == 5
    torch.testing.assert_close(wm.action_masks, sd["_action_masks"])
    torch.testing.assert_close(wm.task_embedding.embedding.weight, sd["_task_emb.weight"])


@pytest.mark.parametrize("t", [0, 2, 4])
def test_forward_with_task_t_is_the_reference_forward_with_embedding_row_t(t):
    sd = reference_state_dict(5, 4, obs_dim=7, action_dims=[2, 3, 1, 3, 2])
    wm = from_tdmpc2(sd, q_dropout=0.0).eval()
    obs = torch.randn(6, 7)
    obs[:, 5:] = 0  # a task with a 5-dim observation, zero-padded as MultitaskWrapper pads
    action = (torch.rand(6, 3) * 2 - 1) * sd["_action_masks"][t]
    task = torch.full((6, 1), t)
    emb = sd["_task_emb.weight"][t].expand(6, -1)  # norm < 1: max_norm leaves it

    z = wm.encode_obs(obs, task=task)
    z_ref = _forward(sd, "_encoder.state", torch.cat([obs, emb], -1), _simnorm)
    torch.testing.assert_close(z, z_ref)
    za = torch.cat([z_ref, emb, action], -1)  # the reference's [task_emb(z) ; a]
    torch.testing.assert_close(
        wm.next_latent(z, action, task), _forward(sd, "_dynamics", za, _simnorm)
    )
    torch.testing.assert_close(wm.reward_logits(z, action, task), _forward(sd, "_reward", za))
    q = wm.q_logits(z, action, task)  # [6, num_q, bins]
    for member in range(NUM_Q):
        torch.testing.assert_close(q[:, member], _forward(sd, "_Qs.params", za, member=member))
    mean = _forward(sd, "_pi", torch.cat([z_ref, emb], -1)).chunk(2, -1)[0]
    expected = torch.tanh(mean * sd["_action_masks"][t])  # the reference masks the mean
    torch.testing.assert_close(wm.policy_action(z, deterministic=True, task=task), expected)
    assert (wm.policy_action(z, task=task)[:, sd["_action_masks"][t] == 0] == 0).all()


def test_a_row_above_norm_one_is_renormalised_as_the_reference_embedding():
    sd = reference_state_dict(3, 4, obs_dim=5, action_dims=[1, 1, 1])
    sd["_task_emb.weight"][1] = torch.tensor([3.0, 0.0, 0.0, 0.0])
    wm = from_tdmpc2(sd, q_dropout=0.0).eval()
    obs = torch.randn(2, 5)
    z = wm.encode_obs(obs, task=torch.ones(2, 1, dtype=torch.long))
    emb = torch.tensor([1.0, 0.0, 0.0, 0.0]).expand(2, -1)  # nn.Embedding(max_norm=1)
    expected = _forward(sd, "_encoder.state", torch.cat([obs, emb], -1), _simnorm)
    torch.testing.assert_close(z, expected, atol=1e-6, rtol=1e-5)


def test_to_tdmpc2_writes_the_reference_multitask_layout():
    sd = reference_state_dict(4, 6, obs_dim=9, action_dims=[2, 2, 1, 2])
    written = to_tdmpc2(from_tdmpc2(sd, q_dropout=0.0))
    assert {k: tuple(v.shape) for k, v in written.items()} == {
        k: tuple(v.shape) for k, v in sd.items()
    }
    for key, value in sd.items():
        torch.testing.assert_close(written[key], value, msg=key)


def test_a_multitask_checkpoint_into_a_single_task_model_names_the_key_and_shape():
    sd = reference_state_dict(30, 4, obs_dim=7, action_dims=[3] * 30)
    single = make_tdmpc_world_model(
        "observation", [7], 3, TDMPCModelSize(LATENT, ENC, MLP, num_q=NUM_Q, q_dropout=0.0)
    )
    with pytest.raises(
        CheckpointMismatchError,
        match=r"_task_emb\.weight: a multi-task .*30 tasks.*shape \(30, 4\)\) into a single-task "
        r"model.*task_dim=4 and num_tasks=30",
    ):
        from_tdmpc2(sd, single)


def test_a_single_task_checkpoint_into_a_multitask_model_names_the_key_and_shape():
    size = TDMPCModelSize(LATENT, ENC, MLP, num_q=NUM_Q, q_dropout=0.0)
    single = to_tdmpc2(make_tdmpc_world_model("observation", [7], 3, size))
    multi = make_tdmpc_world_model(
        "observation", [7], 3, TDMPCModelSize(**{**size.__dict__, "task_dim": 4}), num_tasks=30
    )
    with pytest.raises(
        CheckpointMismatchError,
        match=r"missing _task_emb\.weight \(expected shape \(30, 4\)\): a single-task .*30 tasks",
    ):
        from_tdmpc2(single, multi)


def test_action_masks_of_another_shape_are_named_and_absent_ones_keep_the_models():
    sd = reference_state_dict(3, 4, obs_dim=5, action_dims=[2, 1, 2])
    wrong = {**sd, "_action_masks": torch.ones(3, 5)}
    with pytest.raises(
        CheckpointMismatchError, match=r"_action_masks: expected shape \(3, 2\), found \(3, 5\)"
    ):
        from_tdmpc2(wrong, from_tdmpc2(sd))
    size = TDMPCModelSize(LATENT, ENC, MLP, num_q=NUM_Q, q_dropout=0.0, task_dim=4)
    target = make_tdmpc_world_model("observation", [5], 2, size, num_tasks=3, action_dims=[1, 2, 2])
    without = {k: v for k, v in sd.items() if k != "_action_masks"}
    loaded = from_tdmpc2(without, target)
    torch.testing.assert_close(loaded.action_masks, torch.tensor([[1.0, 0], [1, 1], [1, 1]]))
    torch.testing.assert_close(loaded.task_embedding.embedding.weight, sd["_task_emb.weight"])
