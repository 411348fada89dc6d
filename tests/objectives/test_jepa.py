"""LeWM's world model and JEPALoss: shapes, gradients, and a short training run on a
TwoRoom dataset collected by the project's own code."""

import pytest
import torch
from tensordict import TensorDict

from tcwm_rl.data import collect_dataset, load_dataset, make_window_buffer
from tcwm_rl.diagnostics import effective_rank
from tcwm_rl.loops import OfflineLoop, OfflineLoopConfig, find_checkpoint, recalibrate_batchnorm
from tcwm_rl.models import LeWMModelSize, make_lewm_world_model, make_tdmpc_world_model
from tcwm_rl.models.tdmpc import TDMPCModelSize
from tcwm_rl.objectives import JEPALoss, SIGReg

IMAGE = 32
BLOCK = 10  # frame skip 5 x 2-D actions
SIZE = LeWMModelSize(image_size=IMAGE, latent_dim=32, backbone_dim=64, conv_channels=8)


def windows(batch=6, window=4):
    return TensorDict(
        {
            "pixels": torch.randint(0, 255, (batch, window, 3, IMAGE, IMAGE), dtype=torch.uint8),
            "action": torch.rand(batch, window, BLOCK) * 2 - 1,
        },
        batch_size=[batch, window],
    )


@pytest.mark.parametrize("encoder", ["conv", "vit"])
def test_lewm_world_model_shapes(encoder):
    size = LeWMModelSize(
        encoder=encoder,
        image_size=28,
        latent_dim=16,
        backbone_dim=24,
        vit_patch=14,
        vit_depth=1,
        vit_heads=2,
        conv_channels=4,
    )
    wm = make_lewm_world_model(BLOCK, size).eval()
    z = wm.encode_obs(torch.zeros(2, 3, 3, 28, 28, dtype=torch.uint8))
    assert z.shape == (2, 3, 16)
    pred = wm.next_latent(z, torch.zeros(2, 3, BLOCK))
    assert pred.shape == (2, 3, 16)
    rollout = wm.rollout(z[:, -1], torch.zeros(2, 5, BLOCK), z[:, :2], torch.zeros(2, 2, BLOCK))
    assert rollout.shape == (2, 6, 16)
    with pytest.raises(ValueError, match=r"\[\.\.\., 3, 28, 28\]"):
        wm.encode_obs(torch.zeros(2, 3, 32, 32, dtype=torch.uint8))


def test_jepa_loss_terms_and_gradients_reach_encoder_and_predictor():
    torch.manual_seed(0)
    wm = make_lewm_world_model(BLOCK, SIZE)
    loss = JEPALoss(wm, sigreg_weight=0.1, sigreg=SIGReg(64))
    out = loss(windows())
    assert {"loss_pred", "loss_sigreg", "pred_mse", "sigreg", "effective_rank"} <= set(out.keys())
    assert torch.isclose(out["loss_sigreg"], 0.1 * out["sigreg"])
    (out["loss_pred"] + out["loss_sigreg"]).backward()
    for name in ("encoder", "dynamics"):
        grads = [p.grad for p in getattr(wm, name).parameters() if p.requires_grad]
        assert any(g is not None and g.abs().sum() > 0 for g in grads), name


def test_jepa_loss_rejects_markov_models_and_bad_batches():
    tdmpc = make_tdmpc_world_model("observation", [3], 1, TDMPCModelSize(16, 16, 16, num_q=2))
    with pytest.raises(ValueError, match="history >= 2"):
        JEPALoss(tdmpc)
    loss = JEPALoss(make_lewm_world_model(BLOCK, SIZE))
    with pytest.raises(ValueError, match=r"\[B, W >= 2\]"):
        loss(windows()[:, 0])
    with pytest.raises(ValueError, match="sigreg_weight"):
        JEPALoss(make_lewm_world_model(BLOCK, SIZE), sigreg_weight=-1.0)
    with pytest.raises(ValueError, match="rollout_weight must be >= 0"):
        JEPALoss(make_lewm_world_model(BLOCK, SIZE), rollout_weight=-0.5)
    with pytest.raises(ValueError, match="W >= 3"):
        JEPALoss(make_lewm_world_model(BLOCK, SIZE), rollout_weight=1.0)(windows(window=2))


def test_rollout_term_scores_the_predictors_own_rollout_against_detached_targets():
    torch.manual_seed(0)
    wm = make_lewm_world_model(BLOCK, SIZE)
    for block in wm.dynamics.module.blocks:  # leave AdaLN-zero's identity start: a real rollout
        torch.nn.init.normal_(block.modulation[-1].weight, std=0.1)
    batch = windows(window=4)
    assert "loss_rollout" not in JEPALoss(wm, sigreg=SIGReg(64))(batch)  # off by default
    loss = JEPALoss(wm, sigreg=SIGReg(64), rollout_weight=0.5)
    out = loss(batch)
    assert torch.isclose(out["loss_rollout"], 0.5 * out["rollout_mse"])
    with torch.no_grad():  # the same rollout by hand: each step predicts from its own outputs
        z = wm.encode_obs(batch["pixels"])
        latents = [z[:, 0]]
        for t in range(3):
            latents.append(
                wm.next_latent(torch.stack(latents, 1), batch["action"][:, : t + 1])[:, -1]
            )
        expected = (torch.stack(latents[2:], 1) - z[:, 2:]).pow(2).mean()
    assert torch.isclose(out["rollout_mse"], expected, rtol=1e-4)
    assert not torch.isclose(out["rollout_mse"], out["pred_mse"])
    out["loss_rollout"].backward()
    dynamics = [p.grad for p in wm.dynamics.parameters() if p.grad is not None]
    assert dynamics and any(g.abs().sum() > 0 for g in dynamics)
    # the targets are detached: the rollout term's gradient reaches the first latent only
    leaf = z.clone().requires_grad_()
    wm.encode_obs = lambda *observations: leaf
    loss(batch)["loss_rollout"].backward()
    assert leaf.grad[:, 0].abs().sum() > 0 and leaf.grad[:, 1:].abs().sum() == 0


def test_effective_rank_bounds():
    torch.manual_seed(0)
    assert effective_rank(torch.randn(512, 8)) > 7.5
    assert effective_rank(torch.ones(64, 8)) == 1.0
    assert effective_rank(torch.randn(64, 1) @ torch.randn(1, 8)) < 1.1


def test_short_training_lowers_prediction_loss_and_keeps_rank(tmp_path):
    torch.manual_seed(0)
    data = tmp_path / "data"
    collect_dataset(data, "tworoom", episodes=24, episode_steps=8, image_size=IMAGE, progress=False)
    dataset = load_dataset(data)
    wm = make_lewm_world_model(BLOCK, SIZE)
    loss = JEPALoss(wm, sigreg_weight=0.1, sigreg=SIGReg(256))
    buffer = make_window_buffer(dataset.steps, window=4, batch_size=32)
    loop = OfflineLoop(
        loss,
        buffer,
        torch.optim.AdamW(loss.parameters(), lr=1e-3),
        OfflineLoopConfig(steps=150, log_every=10, checkpoint_every=1000, progress=False),
        tmp_path / "run",
    )
    loop.run()
    first = sum(h["pred_mse"] for h in loop.history[:2]) / 2
    last = sum(h["pred_mse"] for h in loop.history[-3:]) / 3
    assert last < 0.6 * first
    assert loop.history[-1]["effective_rank"] > 4.0  # no collapse: SIGReg keeps it spread
    assert find_checkpoint(tmp_path / "run").is_dir()
    # the SVD of effective_rank runs on the updates the loop logs only (update 151 is not one)
    assert "effective_rank" not in loop.update() and loss.report_diagnostics


def test_batchnorm_recalibration_makes_eval_embeddings_match_training_ones():
    torch.manual_seed(0)
    encoder = make_lewm_world_model(BLOCK, SIZE).encoder.module
    frames = torch.randint(0, 255, (64, 3, IMAGE, IMAGE), dtype=torch.uint8)
    with torch.no_grad():
        train_mode = encoder.train()(frames)
    for m in encoder.modules():
        if isinstance(m, torch.nn.BatchNorm1d):  # stale statistics, as after a fast training
            m.running_mean.fill_(3.0)
            m.running_var.fill_(0.01)
    with torch.no_grad():
        stale = encoder.eval()(frames)
    scale = train_mode.var()
    assert (stale - train_mode).pow(2).mean() > 0.3 * scale
    assert recalibrate_batchnorm(encoder, frames, batch_size=64) == 1
    assert not encoder.training
    with torch.no_grad():
        assert (encoder(frames) - train_mode).pow(2).mean() < 1e-3 * scale


def test_lr_schedule_factors_and_bad_values():
    cosine = OfflineLoopConfig(steps=100, lr_schedule="cosine", warmup_steps=10)
    factors = [cosine.lr_factor(u) for u in range(100)]
    assert factors[0] == pytest.approx(0.1) and factors[9] == pytest.approx(1.0, abs=0.03)
    assert max(factors) <= 1.0 and factors[-1] < 0.01
    assert all(a >= b for a, b in zip(factors[9:], factors[10:], strict=False))  # decays
    assert OfflineLoopConfig(steps=100).lr_factor(50) == 1.0
    with pytest.raises(ValueError, match="train.lr_schedule.*cosine"):
        OfflineLoopConfig(lr_schedule="step")
    with pytest.raises(ValueError, match="train.warmup_steps"):
        OfflineLoopConfig(warmup_steps=-1)


def test_scheduled_lr_resumes_exactly(tmp_path):
    """A cosine run stopped and resumed makes the same updates as an uninterrupted one."""
    torch.manual_seed(0)
    data = tmp_path / "data"
    collect_dataset(data, "tworoom", episodes=6, episode_steps=6, image_size=IMAGE, progress=False)
    dataset = load_dataset(data)

    def loop(out: str) -> OfflineLoop:
        torch.manual_seed(1)
        loss = JEPALoss(make_lewm_world_model(BLOCK, SIZE), sigreg=SIGReg(64))
        config = OfflineLoopConfig(
            steps=6, log_every=1, progress=False, lr_schedule="cosine", warmup_steps=2
        )
        buffer = make_window_buffer(dataset.steps, window=4, batch_size=8)
        optimizer = torch.optim.AdamW(loss.parameters(), lr=1e-3)
        return OfflineLoop(loss, buffer, optimizer, config, tmp_path / out)

    whole = loop("whole")
    whole.run()
    part = loop("part")
    for _ in range(3):  # stopped after 3 of the 6 updates
        part.update()
    part.save()
    resumed = loop("part")
    resumed.run(resume=True)
    assert [h["lr_factor"] for h in resumed.history] == [h["lr_factor"] for h in whole.history[3:]]
    assert resumed.optimizer.param_groups[0]["lr"] == whole.optimizer.param_groups[0]["lr"]
    for a, b in zip(resumed.loss.parameters(), whole.loss.parameters(), strict=True):
        torch.testing.assert_close(a, b)
