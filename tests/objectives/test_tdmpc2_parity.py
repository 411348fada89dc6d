"""TD-MPC2 against golden outputs of the official implementation (fixtures/tdmpc2_reference/):
the same weights give the same forward outputs, two-hot, running scale and one whole update.

The update's random draws are matched by seeding as the generator did (seed 7 before
``_update``): ours draws the same ``randn_like`` / ``randperm`` calls in the same order and
shapes (the loss is time-major inside), so the numbers are the reference's. The q5 fixture's
dropout masks are drawn inside the reference's ``vmap`` and not recorded: there only the
parts before the first dropout draw (TD target, consistency, reward) are compared exactly."""

import pytest
import torch

from tcwm_rl.convert import from_tdmpc2, tdmpc2_target_q, to_tdmpc2
from tcwm_rl.loops import TDMPCUpdater
from tcwm_rl.models.tdmpc import TDMPCModelSize, make_tdmpc_world_model
from tcwm_rl.modules import TwoHot
from tcwm_rl.objectives import TDMPCLoss
from tcwm_rl.objectives.running_scale import RunningScale
from tcwm_rl.recipes.tdmpc import load_reference_state

DROPOUT = {"q2": 0.0, "q5": 0.01}
FORWARD_ATOL = 1e-5


def reference_model(fx, variant, weights):
    state = (
        fx["update"]["state_dict_after"] if weights == "after_update" else fx[weights]["state_dict"]
    )
    return from_tdmpc2(state, q_dropout=DROPOUT[variant]).eval()


def close(ours, theirs, atol=FORWARD_ATOL):
    torch.testing.assert_close(ours.detach(), theirs, atol=atol, rtol=0)


@pytest.mark.parametrize("variant", ["q2", "q5"])
@pytest.mark.parametrize("weights", ["init", "after_update", "perturbed"])
def test_forward_outputs_match_the_reference(tdmpc2_reference, variant, weights):
    fx = tdmpc2_reference(variant)
    wm, ref, inputs = reference_model(fx, variant, weights), fx[weights]["forward"], fx["inputs"]
    action = inputs["action"]
    z = wm.encode_obs(inputs["obs"])
    close(z, ref["z_enc"])
    close(wm.q_logits(z, action).transpose(0, 1), ref["q_all_enc"])
    for suffix, latent in (("enc", z), ("lat", inputs["latent"])):
        close(wm.next_latent(latent, action), ref[f"next_{suffix}"])
        close(wm.reward_logits(latent, action), ref[f"reward_logits_{suffix}"])
        close(wm.predict_reward(latent, action), ref[f"reward_value_{suffix}"])
        torch.manual_seed(fx["seeds"]["q_min"])
        close(wm.predict_q(latent, action, "min"), ref[f"q_min_{suffix}"])
        torch.manual_seed(fx["seeds"]["q_avg"])
        close(wm.predict_q(latent, action, "avg"), ref[f"q_avg_{suffix}"])
        torch.manual_seed(fx["seeds"]["pi"])
        sample, mean, log_std, log_prob, gaussian = wm.policy.module(latent)
        close(sample, ref[f"pi_action_{suffix}"])
        close(mean, ref[f"pi_mean_{suffix}"])
        close(log_std, ref[f"pi_log_std_{suffix}"])
        close(-log_prob, ref[f"pi_entropy_{suffix}"])
        scaled = -log_prob * gaussian * sample.shape[-1] / (log_prob + 1e-8)
        close(scaled, ref[f"pi_scaled_entropy_{suffix}"])


def test_fresh_weights_follow_the_reference_init(tdmpc2_reference):
    """trunc-normal(0.02) weights, zero biases, unit LayerNorms, zero reward and Q heads:
    every tensor's std within 15% of the reference's fresh model (the values themselves
    depend on the reference's construction order, so only their statistics compare)."""
    ref_std = tdmpc2_reference("q2")["init"]["param_std"]
    size = TDMPCModelSize(latent_dim=32, enc_dim=64, mlp_dim=64, num_q=2, q_dropout=0.0)
    torch.manual_seed(0)
    fresh = to_tdmpc2(make_tdmpc_world_model("observation", [5], 1, size))
    assert set(fresh) - {"log_std_min", "log_std_dif"} == set(ref_std)
    for key, std in ref_std.items():
        tensor = fresh[key]
        if key.endswith("ln.weight"):
            assert torch.all(tensor == 1), key
        elif std == 0:  # biases and the zeroed heads
            assert tensor.abs().max() == 0, key
        else:
            assert abs(float(tensor.std()) - std) < 0.15 * std, (key, float(tensor.std()), std)
            assert abs(float(tensor.mean())) < 0.25 * std, key


def test_two_hot_and_running_scale_match_the_reference(tdmpc2_reference):
    fx = tdmpc2_reference("q2")
    ref, two_hot = fx["two_hot"], TwoHot(101, -10.0, 10.0)
    close(two_hot.encode(ref["x"]), ref["two_hot_x"])
    close(two_hot.encode(ref["x_edge"]), ref["two_hot_x_edge"])
    close(two_hot.decode(ref["logits"]), ref["two_hot_inv_logits"])
    close(two_hot.cross_entropy(ref["logits"], ref["x"]), ref["soft_ce_logits_x"])
    close(two_hot.decode(two_hot.encode(ref["x"]).log()), ref["two_hot_inv_log_two_hot_x"], 5e-5)
    scale_ref, scale = fx["running_scale"], RunningScale(0.01)
    scale.update(scale_ref["x"])
    close(scale.value.reshape(1), scale_ref["value_after_update"])
    close(scale(scale_ref["x"]), scale_ref["scaled_x"])


def reference_updater(fx, variant, weights):
    state = {k: v.clone() for k, v in fx[weights]["state_dict"].items()}
    loss = TDMPCLoss(from_tdmpc2(state, q_dropout=DROPOUT[variant]), discount=fx["discount"])
    load_reference_state(loss, state)  # the recipe's loader: weights and target Q-nets
    return TDMPCUpdater(loss)


INFO = {  # reference info key -> ours
    "consistency_loss": "consistency",
    "reward_loss": "reward_ce",
    "value_loss": "value_ce",
    "grad_norm": "grad_norm",
    "pi_loss": "loss_policy",
    "pi_grad_norm": "policy_grad_norm",
    "pi_entropy": "entropy",
    "pi_scaled_entropy": "scaled_entropy",
    "pi_scale": "q_scale",
}


@pytest.mark.parametrize("weights,record", [("init", "update"), ("perturbed", "perturbed_update")])
def test_one_update_matches_the_reference(tdmpc2_reference, reference_slices, weights, record):
    fx = tdmpc2_reference("q2")
    ref = fx[record]
    updater = reference_updater(fx, "q2", weights)
    batch = reference_slices(fx)
    with torch.no_grad():  # the rollout the policy reads, before any step
        torch.manual_seed(fx["seeds"]["update"])
        _, latents = updater.loss.model_terms(batch)
    close(latents, ref["zs"])
    torch.manual_seed(fx["seeds"]["update"])
    metrics = updater.step(batch)
    for theirs, ours in INFO.items():
        assert metrics[ours] == pytest.approx(ref["info"][theirs], abs=1e-5), theirs
    total = metrics["loss_consistency"] + metrics["loss_reward"] + metrics["loss_value"]
    assert total == pytest.approx(ref["info"]["total_loss"], abs=1e-5)
    assert metrics["td_target"] == pytest.approx(float(ref["td_targets"].mean()), abs=1e-5)
    close(updater.loss.q_scale.value.reshape(1), ref["scale_value_after"])
    after = from_tdmpc2(ref["state_dict_after"], q_dropout=0.0)
    for (name, ours), theirs in zip(
        updater.loss.world_model.state_dict().items(), after.state_dict().values(), strict=True
    ):
        torch.testing.assert_close(ours, theirs, atol=1e-4, rtol=0, msg=name)
    target = tdmpc2_target_q(ref["state_dict_after"], after.value.module)
    ours_target = updater.loss.target_qnet_params.flatten_keys(".")
    for name, theirs in target.items():
        torch.testing.assert_close(ours_target[name], theirs, atol=1e-4, rtol=0, msg=name)


def test_q5_update_matches_before_the_dropout_draws(tdmpc2_reference, reference_slices):
    """With dropout the masks are drawn inside the reference's vmap (not recorded): the TD
    target (eval mode, no dropout), consistency and reward terms still match exactly."""
    fx = tdmpc2_reference("q5")
    ref = fx["perturbed_update"]
    updater = reference_updater(fx, "q5", "perturbed")
    torch.manual_seed(fx["seeds"]["update"])
    metrics = updater.step(reference_slices(fx))
    assert metrics["td_target"] == pytest.approx(float(ref["td_targets"].mean()), abs=1e-5)
    assert metrics["consistency"] == pytest.approx(ref["info"]["consistency_loss"], abs=1e-5)
    assert metrics["reward_ce"] == pytest.approx(ref["info"]["reward_loss"], abs=1e-5)
    # the value term differs only by the masks: within a few percent of the reference's
    assert metrics["value_ce"] == pytest.approx(ref["info"]["value_loss"], rel=0.05)
