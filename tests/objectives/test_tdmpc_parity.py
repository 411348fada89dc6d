"""TD-MPC (TOLD) against golden outputs of the official code (fixtures/tdmpc_reference/): the
same weights give the same forward outputs, trajectory values and whole updates, with the loss
and updater built from the package's ``method=tdmpc`` config (``method/tdmpc.yaml``,
``model/told.yaml``), so a wrong setting there fails here too.

Random draws: the reference draws the policy noise one step at a time (``pi(z, min_std)``,
``[B, A]`` per step), ours once for all steps (``[T, B, A]``, time-major). With
``B * A`` a multiple of 16 (the fixture's 32 x 2) torch's CPU ``normal_`` gives the same
numbers both ways (it fills blocks of 16 from one stream of uniforms), so seeding as the
generator did gives the reference's draws."""

from pathlib import Path

import pytest
import torch
from omegaconf import OmegaConf
from tensordict import TensorDict

from tcwm_rl.convert import from_tdmpc, tdmpc_target
from tcwm_rl.loops import TDMPCUpdater
from tcwm_rl.objectives import TDMPCLoss
from tcwm_rl.planners import RewardValueCost
from tcwm_rl.recipes.config import config_dir

FIXTURE = Path(__file__).parents[1] / "fixtures" / "tdmpc_reference" / "tdmpc.pt"
METHOD = OmegaConf.load(config_dir("tdmpc") / "method" / "tdmpc.yaml")
MODEL = OmegaConf.load(config_dir("tdmpc") / "model" / "told.yaml")
WEIGHTS = ("init", "perturbed")


@pytest.fixture(scope="module")
def fx():
    return torch.load(FIXTURE, weights_only=True)


def close(ours, theirs, atol=1e-5):
    torch.testing.assert_close(ours.detach(), theirs, atol=atol, rtol=0)


def told(state):
    """Our TOLD at the reference's weights, with ``model=told``'s policy noise."""
    policy = MODEL.model.parts.policy
    return from_tdmpc(state, noise_std=policy.noise_std, noise_clip=policy.noise_clip)


def updater_at(fx, weights):
    """Our TD-MPC update at the fixture's weights: the config's loss and optimiser settings."""
    loss = TDMPCLoss(told(fx[weights]["model"]), **METHOD.loss)
    updater = TDMPCUpdater(loss, **METHOD.optim)
    tdmpc_target(fx[weights]["model_target"], loss)  # after: SoftUpdate's init copies online
    return updater


def slices(fx, weighted=True):
    """The reference batch (``obs [B]``, ``next_obses``/``action``/``reward`` ``[H + 1, B]``)
    as our ``[B, H]`` slices; the ``H + 1``-th step is sampled but unused by the reference."""
    b, horizon = fx["batch"], fx["config"]["horizon"]

    def batch_major(x):
        return x[:horizon].transpose(0, 1).contiguous()

    obs = torch.cat([b["obs"][None], b["next_obses"][: horizon - 1]])
    reward = batch_major(b["reward"])
    td = TensorDict(
        {
            "observation": batch_major(obs),
            "action": batch_major(b["action"]),
            "next": {
                "observation": batch_major(b["next_obses"]),
                "reward": reward,
                "terminated": torch.zeros_like(reward, dtype=torch.bool),
            },
        },
        batch_size=reward.shape[:2],
    )
    if weighted:
        td["priority_weight"] = b["weights"][:, None].expand(td.batch_size).clone()
    return td


def test_the_method_config_is_the_fixtures_reference_config(fx):
    cfg = fx["config"]
    ours = {
        "discount": METHOD.loss.discount,
        "rho": METHOD.loss.rho,
        "consistency_coef": METHOD.loss.consistency_coef,
        "reward_coef": METHOD.loss.reward_coef,
        "value_coef": METHOD.loss.value_coef,
        "lr": METHOD.optim.lr,
        "grad_clip_norm": METHOD.optim.grad_clip,
        "tau": METHOD.optim.tau,
        "update_freq": METHOD.optim.target_update_every,
        "min_std": MODEL.model.parts.policy.noise_std,
    }
    assert ours == {k: cfg[k] for k in ours}


@pytest.mark.parametrize("weights", WEIGHTS)
def test_forward_outputs_match_the_reference(fx, weights):
    wm, ref, inputs = told(fx[weights]["model"]), fx[weights]["forward"], fx["inputs"]
    z, a = inputs["latent"], inputs["action"]
    close(wm.encode_obs(inputs["obs"]), ref["h"])
    close(wm.next_latent(z, a), ref["next_latent"])
    close(wm.predict_reward(z, a), ref["reward"])
    q = wm.q_logits(z, a)  # [B, 2, 1]
    close(q[:, 0], ref["q1"])
    close(q[:, 1], ref["q2"])
    close(wm.policy_action(z, deterministic=True), ref["pi_mean"])
    torch.manual_seed(fx["seeds"]["pi"])
    close(wm.policy_action(z), ref["pi_sample"])


@pytest.mark.parametrize("weights", WEIGHTS)
def test_trajectory_values_match_estimate_value(fx, weights):
    wm, ref = told(fx[weights]["model"]), fx[weights]["estimate_value"]
    actions = ref["actions"].transpose(0, 1)  # the reference's [H, N, A] -> [N, H, A]
    cost = RewardValueCost(wm, fx["config"]["discount"], q_reduction=METHOD.cost.q_reduction)
    with torch.no_grad():
        latents = wm.rollout(wm.encode_obs(fx["inputs"]["obs"][: actions.shape[0]]), actions)
        torch.manual_seed(fx["seeds"]["estimate_value"])  # the terminal pi(z, min_std) draw
        out = cost(TensorDict({"latent": latents, "action": actions}, actions.shape[:1]))
    close(-out["cost"], ref["value"].squeeze(-1))


def approx(theirs):
    """A float32 reference number: the fixture's sums reach 1e6 (its outliers pass the clamps)."""
    return pytest.approx(theirs, rel=1e-6, abs=1e-5)


def unweighted_terms(loss, fx, seed, clamp):
    """Our model terms on the batch without ``priority_weight``, at the seed of the step (the
    same draws), with or without the loss clamp."""
    kept, loss.loss_clamp = loss.loss_clamp, loss.loss_clamp if clamp else None
    try:
        with torch.no_grad():
            torch.manual_seed(seed)
            return loss.model_terms(slices(fx, weighted=False))[0]
    finally:
        loss.loss_clamp = kept


def check_update(fx, updater, ref, seed, horizon):
    """One ``updater.step`` against the reference's ``TDMPC.update``.

    Units: the reference's ``consistency_loss`` / ``reward_loss`` / ``value_loss`` are means
    over slices of the rho-weighted sums over the horizon, unweighted and before its clamp;
    its ``total_loss`` the unweighted mean of the clamped, coefficient-weighted sums; its
    ``weighted_loss`` ``mean(weights x total)``, whose gradient it scales by 1 / H with a
    hook. Our terms are clamped, divided by H and weighted by ``priority_weight`` in the loss
    itself: so ours x H are the reference's numbers, and our gradient (norm) is the
    reference's as it is.
    """
    loss, batch = updater.loss, slices(fx)
    unclamped = unweighted_terms(loss, fx, seed, clamp=False)
    for theirs, ours in (
        ("consistency_loss", "consistency"),
        ("reward_loss", "reward_ce"),
        ("value_loss", "value_ce"),
    ):
        assert horizon * float(unclamped[ours]) == approx(ref["info"][theirs]), theirs
    clamped = unweighted_terms(loss, fx, seed, clamp=True)
    total = sum(float(v) for k, v in clamped.items() if k.startswith("loss_"))
    assert horizon * total == approx(ref["info"]["total_loss"])

    torch.manual_seed(seed)
    metrics = updater.step(batch)
    total = metrics["loss_consistency"] + metrics["loss_reward"] + metrics["loss_value"]
    assert horizon * total == approx(ref["info"]["weighted_loss"])
    assert metrics["grad_norm"] == approx(ref["info"]["grad_norm"])
    # the policy term: a sum over the H + 1 latents in both, no 1 / H
    assert metrics["loss_policy"] == approx(ref["info"]["pi_loss"])
    close(batch["td_error"][:, 0], ref["priorities"].squeeze(-1))  # clamped at 1e4 in both
    after = from_tdmpc(ref["model_after"])
    for (name, ours), theirs in zip(
        loss.world_model.state_dict().items(), after.state_dict().values(), strict=True
    ):
        torch.testing.assert_close(ours, theirs, atol=1e-4, rtol=0, msg=name)


def check_target(loss, model_target):
    """Our target encoder and Q-nets against the reference's ``model_target``, key by key (the
    two parts of it TD-MPC reads; it EMAs its dynamics, reward and policy too, never read)."""
    encoder = loss.target_encoder_params.flatten_keys(".")
    qnets = loss.target_qnet_params.flatten_keys(".")  # q1.<layer>.<field> -> _Q1.<layer>...
    ours = {f"_encoder.{k}": v for k, v in encoder.items()}
    ours |= {f"_Q{k[1]}.{k[3:]}": v for k, v in qnets.items()}
    assert sorted(ours) == sorted(k for k in model_target if k.startswith(("_encoder", "_Q")))
    for key, value in ours.items():
        torch.testing.assert_close(value, model_target[key], atol=1e-4, rtol=0, msg=key)


@pytest.mark.parametrize("weights", WEIGHTS)
def test_one_update_matches_the_reference(fx, weights):
    """``update(step=0)``: the model and policy steps and the EMA of the target (0 % 2 == 0)."""
    ref, horizon = fx[weights]["update"], fx["config"]["horizon"]
    updater = updater_at(fx, weights)
    check_update(fx, updater, ref, fx["seeds"]["update"], horizon)
    check_target(updater.loss, ref["model_target_after"])


def test_a_second_update_matches_and_leaves_the_target(fx):
    """``update(step=1)`` after the first: Adam's second step, and no EMA (update_freq 2)."""
    horizon, ref = fx["config"]["horizon"], fx["perturbed"]
    updater = updater_at(fx, "perturbed")
    torch.manual_seed(fx["seeds"]["update"])
    updater.step(slices(fx))
    check_update(fx, updater, ref["second_update"], fx["seeds"]["second_update"], horizon)
    check_target(updater.loss, ref["update"]["model_target_after"])
