"""TDMPCLoss's latent objectives (TD-MPC's Figure 10 ablation): each term against its
definition, the decoder only where reconstruction needs it, and a recipe update with each."""

import math

import pytest
import torch
from tensordict import TensorDict
from torch import nn

from tcwm_rl.models import TDMPCModelSize, make_tdmpc_world_model
from tcwm_rl.models.tdmpc import tdmpc_decoder
from tcwm_rl.models.told import (
    told_decoder,
    told_dynamics,
    told_encoder,
    told_policy,
    told_reward,
    told_value,
)
from tcwm_rl.objectives import TDMPCLoss
from tcwm_rl.objectives.tdmpc import LATENT_OBJECTIVES, latent_info_nce
from tcwm_rl.recipes import tdmpc
from tcwm_rl.recipes.config import ConfigError, compose_config
from tcwm_rl.recipes.validation import validate_config

SIZE = TDMPCModelSize(latent_dim=8, enc_dim=16, mlp_dim=16, num_q=2, num_bins=11)
OBS, ACT, B, T = 3, 2, 5, 3
COEF, RHO, TAU = 3.0, 0.5, 0.2


def world_model(reconstruction=False, **parts):
    torch.manual_seed(0)
    return make_tdmpc_world_model(
        "observation", [OBS], ACT, SIZE, reconstruction=reconstruction, **parts
    )


def batch(seed=1, constant_obs=False):
    g = torch.Generator().manual_seed(seed)
    obs = torch.randn(B, T, OBS, generator=g)
    nxt = torch.randn(B, T, OBS, generator=g)
    if constant_obs:  # every step of a slice sees one observation
        obs = obs[:, :1].expand(B, T, OBS).clone()
        nxt = obs.clone()
    return TensorDict(
        {
            "observation": obs,
            "action": torch.rand(B, T, ACT, generator=g) * 2 - 1,
            "next": {
                "observation": nxt,
                "reward": torch.rand(B, T, 1, generator=g),
                "terminated": torch.zeros(B, T, 1, dtype=torch.bool),
            },
        },
        [B, T],
    )


def cos(u, v):
    return float(u @ v / (u.norm() * v.norm()))


def by_hand(wm, td, objective):
    """The latent term from its definition: step by step, slice by slice."""
    enc, dyn = wm.encoder.module, wm.dynamics.module
    total = 0.0
    for b in range(B):
        z = enc(td["observation"][b, 0])
        per_slice = 0.0
        for t in range(T):
            z = dyn(z, td["action"][b, t])
            if objective == "consistency":
                term = ((z - enc(td["next", "observation"][b, t])) ** 2).mean()
            elif objective == "reconstruction":
                term = ((wm.decoder.module(z) - td["next", "observation"][b, t]) ** 2).mean()
            else:  # InfoNCE over the slices' predictions at this step
                zs = []
                for j in range(B):  # every slice's prediction at step t
                    zj = enc(td["observation"][j, 0])
                    for s in range(t + 1):
                        zj = dyn(zj, td["action"][j, s])
                    zs.append(zj)
                targets = [enc(td["next", "observation"][j, t]) for j in range(B)]
                logits = [cos(zs[b], targets[j]) / TAU for j in range(B)]
                term = math.log(sum(math.exp(x) for x in logits)) - logits[b]
            per_slice += RHO**t * float(term)
        total += per_slice / T
    return COEF * total / B


@pytest.mark.parametrize("objective", ["consistency", "reconstruction", "contrastive"])
def test_each_latent_term_is_its_definition(objective):
    wm = world_model(reconstruction=objective == "reconstruction")
    loss = TDMPCLoss(
        wm,
        rho=RHO,
        consistency_coef=COEF,
        latent_objective=objective,
        contrastive_temperature=TAU,
    )
    td = batch()
    out, _ = loss.model_terms(td)
    with torch.no_grad():
        expected = by_hand(wm, td, objective)
    assert out[f"loss_{objective}"].item() == pytest.approx(expected, rel=1e-5)
    others = {f"loss_{o}" for o in LATENT_OBJECTIVES} - {f"loss_{objective}"}
    assert not others & set(out.keys())
    # the consistency error is reported for every objective (a diagnostic of the dynamics)
    consistency = TDMPCLoss(wm, rho=RHO, consistency_coef=COEF).model_terms(td)[0]
    assert out["consistency"].item() == pytest.approx(consistency["consistency"].item())
    assert not out["consistency"].requires_grad


def test_none_has_no_latent_term_and_no_gradient_from_one():
    wm = world_model()
    td = batch()
    none = TDMPCLoss(wm, latent_objective="none", reward_coef=0.0, value_coef=0.0)
    out, _ = none.model_terms(td)
    terms = {k for k in out.keys() if k.startswith("loss_")}  # noqa: SIM118 (a TensorDict)
    assert terms == {"loss_reward", "loss_value"}
    assert out["consistency"] > 0  # still reported, detached
    sum(v for k, v in out.items() if k.startswith("loss_")).backward()
    assert all(p.grad is None or not p.grad.any() for p in wm.dynamics.parameters())
    assert all(p.grad is None or not p.grad.any() for p in wm.encoder.parameters())
    wm.zero_grad()
    consistency = TDMPCLoss(wm, reward_coef=0.0, value_coef=0.0).model_terms(td)[0]
    consistency["loss_consistency"].backward()  # the term none leaves out moves the dynamics
    assert any(p.grad.abs().sum() > 0 for p in wm.dynamics.parameters())
    # the other terms are the same with and without the latent term
    both = [TDMPCLoss(wm, latent_objective=o).model_terms(td)[0] for o in ("none", "consistency")]
    for key in ("loss_reward", "loss_value", "td_target"):
        assert both[0][key].item() == pytest.approx(both[1][key].item())


def test_contrastive_is_low_for_exact_predictions_and_higher_for_shuffled_ones():
    x = torch.randn(16, 8, generator=torch.Generator().manual_seed(0))
    matched = latent_info_nce(x, x, 0.1)
    perm = torch.randperm(16, generator=torch.Generator().manual_seed(1))
    shuffled = latent_info_nce(x[perm], x, 0.1)
    assert matched.shape == (16,) and matched.mean() < 0.05
    assert shuffled.mean() > math.log(16) / 2 > 10 * matched.mean()

    class Identity(nn.Module):  # a dynamics whose prediction is the latent it is given
        def forward(self, latent, action):
            return latent

    wm = world_model(dynamics=Identity())
    loss = TDMPCLoss(wm, consistency_coef=1.0, latent_objective="contrastive")
    td = batch(constant_obs=True)  # the next latent is the latent: predictions equal targets
    exact = loss.model_terms(td)[0]["contrastive"]
    td["next", "observation"] = td["next", "observation"][torch.roll(torch.arange(B), 1)]
    shifted = loss.model_terms(td)[0]["contrastive"]  # each slice's target is another's
    chance = math.log(B) * sum(RHO**t for t in range(T)) / T  # logits all equal
    assert exact < chance / 2 < chance < shifted


def test_contrastive_uses_the_target_encoder_and_reconstruction_does_not():
    wm = world_model(reconstruction=True)
    td = batch()
    for objective, moves in (("contrastive", True), ("reconstruction", False)):
        loss = TDMPCLoss(wm, latent_objective=objective, target_encoder=True)
        before = loss.model_terms(td)[0][objective]
        loss.target_encoder_params.apply(lambda p: p.data.add_(0.3))
        after = loss.model_terms(td)[0][objective]
        assert (abs(after - before) > 1e-4) == moves, objective


def test_reconstruction_trains_the_decoder_and_needs_one():
    wm = world_model(reconstruction=True)
    loss = TDMPCLoss(wm, latent_objective="reconstruction")
    loss.model_terms(batch())[0]["loss_reconstruction"].backward()
    assert all(p.grad is not None and p.grad.abs().sum() > 0 for p in wm.decoder.parameters())
    with pytest.raises(ValueError, match="needs a world model with a 'decoder'"):
        TDMPCLoss(world_model(), latent_objective="reconstruction")
    with pytest.raises(ValueError, match="a decoder part needs reconstruction=True"):
        world_model(decoder=tdmpc_decoder([OBS], SIZE))
    with pytest.raises(ValueError, match=r"outputs a state vector \[obs_dim\]"):
        tdmpc_decoder([3, 64, 64], SIZE)
    with pytest.raises(ValueError, match=r"outputs a state vector \[obs_dim\]"):
        told_decoder([3, 64, 64], SIZE)


def test_a_bad_objective_or_temperature_is_a_named_error():
    with pytest.raises(ValueError, match=r"latent_objective must be one of \('consistency', "):
        TDMPCLoss(world_model(), latent_objective="recon")
    with pytest.raises(ValueError, match="contrastive_temperature must be > 0"):
        TDMPCLoss(world_model(), contrastive_temperature=0.0)
    cfg = compose_config(tdmpc.CONFIG_DIR, overrides=["loss.latent_objective=recon"])
    valid = "one of 'consistency', 'reconstruction', 'contrastive', 'none', got 'recon'"
    with pytest.raises(ConfigError, match=f"loss.latent_objective must be {valid}"):
        validate_config(cfg, "tdmpc")
    cfg = compose_config(tdmpc.CONFIG_DIR, overrides=["loss.contrastive_temperature=0"])
    with pytest.raises(ConfigError, match="loss.contrastive_temperature must be a number > 0"):
        validate_config(cfg, "tdmpc")


METHOD_OVERRIDES = {"tdmpc2": [], "tdmpc": ["method=tdmpc", "action_repeat=2"]}


def recipe_config(method, objective, tdmpc_tiny, tmp_path, *extra):
    overrides = [*tdmpc_tiny, *METHOD_OVERRIDES[method], f"loss.latent_objective={objective}"]
    overrides += [f"output_dir={tmp_path}", *extra]
    return compose_config(tdmpc.CONFIG_DIR, overrides=overrides)


@pytest.mark.parametrize("method", ["tdmpc2", "tdmpc"])
def test_the_decoder_is_built_only_for_reconstruction(method, tdmpc_tiny, tmp_path):
    models = {}
    for objective in LATENT_OBJECTIVES:
        cfg = recipe_config(method, objective, tdmpc_tiny, tmp_path)
        validate_config(cfg, "tdmpc")
        models[objective] = tdmpc.build_updater(cfg, [OBS], ACT, 0.99).loss.world_model
    default = set(models["consistency"].state_dict())
    assert not any("decoder" in k for k in default)
    for objective in ("contrastive", "none"):
        assert models[objective].decoder is None and set(models[objective].state_dict()) == default
    decoder = models["reconstruction"].decoder.module  # the encoder's layout's
    expected = told_decoder if method == "tdmpc" else tdmpc_decoder
    layout = [type(m).__name__ for m in expected([OBS], tdmpc.tdmpc_model_size(cfg))]
    assert [type(m).__name__ for m in decoder] == layout
    assert decoder[-1].out_features == OBS
    cfg = recipe_config(
        method,
        "consistency",
        tdmpc_tiny,
        tmp_path,
        "+model.parts.decoder._target_=tcwm_rl.models.tdmpc.tdmpc_decoder",
    )
    with pytest.raises(ConfigError, match="model.parts.decoder is built for .*reconstruction"):
        tdmpc.build_updater(cfg, [OBS], ACT, 0.99)


def test_a_named_decoder_replaces_the_default(tdmpc_tiny, tmp_path):
    cfg = recipe_config(
        "tdmpc2",
        "reconstruction",
        tdmpc_tiny,
        tmp_path,
        "+model.parts.decoder._target_=tcwm_rl.models.told.told_decoder",
    )
    decoder = tdmpc.build_updater(cfg, [OBS], ACT, 0.99).loss.world_model.decoder.module
    assert isinstance(decoder[1], nn.ELU)


@pytest.mark.parametrize("method", ["tdmpc2", "tdmpc"])
@pytest.mark.parametrize("objective", LATENT_OBJECTIVES)
def test_the_recipe_runs_two_updates_with_each_objective(
    method, objective, tdmpc_tiny, tmp_path, slice_batch_of
):
    cfg = recipe_config(method, objective, tdmpc_tiny, tmp_path)
    validate_config(cfg, "tdmpc")
    loop = tdmpc.build(cfg)
    updater = loop.updater
    wm = updater.loss.world_model
    start = [p.detach().clone() for p in wm.parameters()]
    td = slice_batch_of(batch=16, horizon=3, obs_dim=3, action_dim=1)  # Pendulum's sizes
    if method == "tdmpc":  # the prioritised buffer's weights
        td.set("priority_weight", torch.ones(16, 3))
    metrics = [updater.step(td.clone()) for _ in range(2)]
    assert updater.num_updates == 2
    assert all(math.isfinite(v) for m in metrics for v in m.values())
    latent = {f"loss_{o}" for o in LATENT_OBJECTIVES} & set(metrics[-1])
    assert latent == (set() if objective == "none" else {f"loss_{objective}"})
    moved = [not torch.equal(a, p) for a, p in zip(start, wm.parameters(), strict=True)]
    assert all(moved[i] for i, (n, _) in enumerate(wm.named_parameters()) if "dynamics" in n)
    if objective == "reconstruction":
        assert all(moved[i] for i, (n, _) in enumerate(wm.named_parameters()) if "decoder" in n)


def test_told_parts_with_a_told_decoder_form_a_world_model():
    size = TDMPCModelSize(latent_dim=8, enc_dim=16, mlp_dim=16, num_q=2, num_bins=0)
    wm = make_tdmpc_world_model(
        "observation",
        [OBS],
        ACT,
        size,
        reconstruction=True,
        encoder=told_encoder([OBS], size),
        dynamics=told_dynamics(ACT, size),
        reward=told_reward(ACT, size),
        value=told_value(ACT, size),
        policy=told_policy(ACT, size),
        decoder=told_decoder([OBS], size),
    )
    w = wm.decoder.module[0].weight  # orthogonal (16 x 8): columns orthonormal
    assert torch.allclose(w.T @ w, torch.eye(8), atol=1e-5)
    loss = TDMPCLoss(wm, latent_objective="reconstruction", target_encoder=True, entropy_coef=0)
    assert loss(batch())["loss_reconstruction"] > 0
