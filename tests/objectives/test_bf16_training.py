"""LeWM's objective under bf16 autocast (Lightning's ``precision: bf16``): SIGReg as the
reference computes it there, and a JEPA update that keeps fp32 weights."""

import torch
from tensordict import TensorDict

from tcwm_rl.data import make_window_buffer
from tcwm_rl.loops import OfflineLoop, OfflineLoopConfig
from tcwm_rl.models import LeWMModelSize, make_lewm_world_model
from tcwm_rl.objectives import JEPALoss, SIGReg

IMAGE, BLOCK = 32, 10


def test_sigreg_under_bf16_autocast_equals_the_references(reference_lewm):
    # the reference projects bf16 embeddings with float32 directions (cast by autocast) and
    # multiplies by float32 knots, so its phases are float32; value and gradient must agree
    reference = reference_lewm.SIGReg(knots=17, num_proj=256)
    ours = SIGReg(num_projections=256, num_knots=17)
    torch.manual_seed(0)
    x = (torch.randn(64, 4, 48) * 1.5).requires_grad_()
    weight = torch.randn(48, 48) / 48**0.5
    grads = []
    with torch.autocast("cpu", dtype=torch.bfloat16):
        emb = torch.nn.functional.linear(x, weight)  # bf16, as an encoder's output there
        assert emb.dtype == torch.bfloat16
        torch.manual_seed(5)
        ref_value = reference(emb.transpose(0, 1))  # (T, B, D)
        torch.manual_seed(5)
        our_value = ours(emb)  # (B, T, D)
        for value in (ref_value, our_value):
            grads.append(torch.autograd.grad(value, x, retain_graph=True)[0])
    assert our_value.item() == ref_value.item()
    torch.testing.assert_close(grads[1], grads[0], rtol=1e-6, atol=1e-9)


def test_jepa_update_under_bf16_autocast_keeps_fp32_weights(tmp_path):
    torch.manual_seed(0)
    size = LeWMModelSize(image_size=IMAGE, latent_dim=16, backbone_dim=32, conv_channels=4)
    loss = JEPALoss(make_lewm_world_model(BLOCK, size), sigreg=SIGReg(64))
    seen = []
    loss.world_model.encoder.module.register_forward_hook(lambda m, i, z: seen.append(z.dtype))
    n = 24
    steps = TensorDict(
        {
            "pixels": torch.randint(0, 255, (n, 3, IMAGE, IMAGE), dtype=torch.uint8),
            "action": torch.rand(n, BLOCK) * 2 - 1,
            "episode": torch.arange(n) // 8,
        },
        [n],
    )
    loop = OfflineLoop(
        loss,
        make_window_buffer(steps, window=4, batch_size=6),
        torch.optim.AdamW(loss.parameters(), lr=1e-3),
        OfflineLoopConfig(steps=2, log_every=1, progress=False, precision="bf16"),
        tmp_path / "run",
    )
    loop.run()
    assert seen == [torch.bfloat16] * 2
    assert all(
        torch.isfinite(torch.tensor(h["loss_pred"] + h["loss_sigreg"])) for h in loop.history
    )
    assert all(p.dtype == torch.float32 for p in loss.parameters())
