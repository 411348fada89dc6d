import pytest
import torch
from torch import nn
from torch.nn import functional as F

from tcwm_rl.modules import ActionConditionedPredictor, AdaLNZeroBlock
from tcwm_rl.modules.predictor import SMALL_KEYS, causal_attention

SMALL = {"depth": 2, "num_heads": 4, "head_dim": 8, "mlp_dim": 64, "max_history": 6}


def randomise_modulation_(module: nn.Module, std: float = 0.2) -> None:
    """Move every AdaLN-zero block off its zero init, so the blocks stop being the identity."""
    for block in module.modules():
        if isinstance(block, AdaLNZeroBlock):
            nn.init.normal_(block.modulation[-1].weight, std=std)
            nn.init.normal_(block.modulation[-1].bias, std=std)


def make_predictor(**kwargs) -> ActionConditionedPredictor:
    torch.manual_seed(0)
    predictor = ActionConditionedPredictor(10, 3, **{**SMALL, **kwargs})
    randomise_modulation_(predictor)
    return predictor


@pytest.mark.parametrize("lead", [(), (5,), (2, 3)])
def test_output_shapes_for_any_leading_dims(lead: tuple[int, ...]):
    predictor = make_predictor()
    latents, actions = torch.randn(*lead, 4, 10), torch.randn(*lead, 4, 3)
    assert predictor(latents, actions).shape == (*lead, 4, 10)
    assert predictor.predict_next(latents, actions).shape == (*lead, 10)


@pytest.mark.parametrize("keys", range(1, SMALL_KEYS + 3))
def test_causal_attention_equals_sdpa_with_gradients(keys: int):
    """The elementwise path (up to SMALL_KEYS keys) and the SDPA path against a causal SDPA over
    all positions, for every number of trailing queries; gradients too."""
    torch.manual_seed(keys)
    q, k, v = (torch.randn(3, keys, 2, 8, requires_grad=True) for _ in range(3))
    full = F.scaled_dot_product_attention(
        *(t.transpose(1, 2) for t in (q, k, v)), is_causal=True
    ).transpose(1, 2)
    for queries in range(1, keys + 1):
        out = causal_attention(q[:, -queries:], k, v)
        torch.testing.assert_close(out, full[:, -queries:])
        weights = torch.randn_like(out)
        ours = torch.autograd.grad((out * weights).sum(), (q, k, v), allow_unused=True)
        want = torch.autograd.grad(
            (full[:, -queries:] * weights).sum(), (q, k, v), retain_graph=True
        )
        for a, b in zip(ours, want, strict=True):  # one key: the queries have no influence
            torch.testing.assert_close(torch.zeros_like(b) if a is None else a, b)


def test_adaln_zero_block_is_identity_at_init():
    torch.manual_seed(0)
    block = AdaLNZeroBlock(16, num_heads=2, head_dim=8, mlp_dim=32, cond_dim=5)
    x, c = torch.randn(3, 4, 16), torch.randn(3, 4, 5)
    assert torch.equal(block(x, c), x)
    randomise_modulation_(block)
    assert not torch.allclose(block(x, c), x)


def test_default_config_is_lewm_sized():
    predictor = ActionConditionedPredictor(192, 2)
    assert len(predictor.blocks) == 6
    block = predictor.blocks[0]
    assert (block.num_heads, block.head_dim) == (16, 64)
    assert block.mlp[0].out_features == 2048
    assert predictor.input_proj.out_features == 16 * 64
    assert ActionConditionedPredictor(192, 2, model_dim=192).input_proj.out_features == 192


@pytest.mark.parametrize("perturb", ["latent", "action"])
def test_predictor_is_causal_over_time(perturb: str):
    predictor = make_predictor()
    latents, actions = torch.randn(4, 6, 10), torch.randn(4, 6, 3)
    base = predictor(latents, actions)
    t = 2
    if perturb == "latent":
        latents = latents.clone()
        latents[:, t] += torch.randn(4, 10)
    else:
        actions = actions.clone()
        actions[:, t] += torch.randn(4, 3)
    out = predictor(latents, actions)
    torch.testing.assert_close(out[:, :t], base[:, :t], rtol=0, atol=1e-6)
    change = (out[:, t:] - base[:, t:]).abs().amax(dim=(0, 2))  # per position >= t
    assert (change > 1e-3).all(), change


def test_gradients_reach_every_parameter():
    predictor = make_predictor()
    steps = predictor.max_history  # every positional embedding row is used
    latents, actions = torch.randn(4, steps, 10), torch.randn(4, steps, 3)
    loss = (predictor(latents, actions) - torch.randn(4, steps, 10)).square().mean()
    loss.backward()
    for name, param in predictor.named_parameters():
        assert param.grad is not None and param.grad.abs().sum() > 0, name


def test_too_long_history_and_mismatched_inputs_raise():
    predictor = make_predictor()
    with pytest.raises(ValueError, match="max_history=6"):
        predictor(torch.randn(2, 7, 10), torch.randn(2, 7, 3))
    with pytest.raises(ValueError, match="action_dim=3"):
        predictor(torch.randn(2, 4, 10), torch.randn(2, 4, 2))
    with pytest.raises(ValueError, match="latent_dim=10"):
        predictor(torch.randn(2, 4, 9), torch.randn(2, 4, 3))


def test_predict_next_equals_last_position_of_forward():
    predictor = make_predictor()
    latents, actions = torch.randn(2, 3, 5, 10), torch.randn(2, 3, 5, 3)
    torch.testing.assert_close(
        predictor.predict_next(latents, actions), predictor(latents, actions)[..., -1, :]
    )


def test_dropout_is_active_in_training_only():
    predictor = make_predictor(dropout=0.5)
    latents, actions = torch.randn(2, 4, 10), torch.randn(2, 4, 3)
    assert not torch.allclose(predictor(latents, actions), predictor(latents, actions))
    predictor.eval()
    torch.testing.assert_close(predictor(latents, actions), predictor(latents, actions))


def test_block_extend_with_cache_equals_the_causal_forward():
    torch.manual_seed(0)
    block = AdaLNZeroBlock(16, num_heads=2, head_dim=8, mlp_dim=32, cond_dim=5)
    randomise_modulation_(block)
    x, c = torch.randn(3, 5, 16), torch.randn(3, 5, 5)
    full = block(x, c)
    m = block.modulation(c)  # extend takes the conditioning's modulation
    head, cache = block.extend(x[:, :2], m[:, :2])  # two positions at once, then one by one
    outs = [head]
    for t in range(2, 5):
        out, cache = block.extend(x[:, t : t + 1], m[:, t : t + 1], cache)
        outs.append(out)
    torch.testing.assert_close(torch.cat(outs, dim=1), full)
    assert cache[0].shape == (3, 5, 2, 8)  # [B, positions, heads, head_dim]
    tail, _ = block.extend(x[:, 3:], m[:, 3:], block.extend(x[:, :3], m[:, :3])[1])
    torch.testing.assert_close(tail, full[:, 3:])  # several new positions after a cache
    last, _ = block.extend(x, m, last_only=True)
    torch.testing.assert_close(last, full[:, -1:])


def windowed_loop(predictor, latent, actions, past_latents, past_actions, history):
    """The reference rollout: the predictor on each window of the last ``history`` latents."""
    window_z = [] if past_latents is None else list(past_latents.unbind(-2))
    window_a = [] if past_actions is None else list(past_actions.unbind(-2))
    window_z.append(latent)
    for t in range(actions.shape[-2]):
        window_a.append(actions[..., t, :])
        z = torch.stack(window_z[-history:], dim=-2)
        window_z.append(predictor(z, torch.stack(window_a[-history:], dim=-2))[..., -1, :])
    return torch.stack(window_z[-actions.shape[-2] - 1 :], dim=-2)


@pytest.mark.parametrize("history", [1, 2, 3, 6])
@pytest.mark.parametrize("past", [0, 1, 3])
@pytest.mark.parametrize("steps", [1, 5])
def test_rollout_window_equals_the_windowed_loop(history: int, past: int, steps: int):
    predictor = make_predictor().eval()
    latent, actions = torch.randn(2, 4, 10), torch.randn(2, 4, steps, 3)
    past_z = torch.randn(2, 4, past, 10) if past else None
    past_a = torch.randn(2, 4, past, 3) if past else None
    out = predictor.rollout_window(latent, actions, past_z, past_a, history)
    assert out.shape == (2, 4, steps + 1, 10)
    torch.testing.assert_close(
        out, windowed_loop(predictor, latent, actions, past_z, past_a, history)
    )


def test_rollout_window_rejects_bad_shapes():
    predictor = make_predictor()
    with pytest.raises(ValueError, match="max_history=6"):
        predictor.rollout_window(torch.randn(2, 10), torch.randn(2, 3, 3), None, None, 7)
    with pytest.raises(ValueError, match="action_dim=3"):
        predictor.rollout_window(torch.randn(2, 10), torch.randn(2, 3, 2), None, None, 3)
    with pytest.raises(ValueError, match="leading dims"):
        predictor.rollout_window(
            torch.randn(2, 10), torch.randn(2, 3, 3), torch.randn(4, 2, 10), torch.randn(4, 2, 3), 3
        )


def test_rollout_window_runs_a_broadcast_past_like_the_expanded_one():
    predictor = make_predictor().eval()
    latent, actions = torch.randn(2, 4, 10), torch.randn(2, 4, 5, 3)
    past_z, past_a = torch.randn(2, 1, 3, 10), torch.randn(2, 1, 3, 3)  # one past per env
    expanded = (past_z.expand(2, 4, 3, 10), past_a.expand(2, 4, 3, 3))
    torch.testing.assert_close(
        predictor.rollout_window(latent, actions, past_z, past_a, 3),
        windowed_loop(predictor, latent, actions, *expanded, 3),
    )


def test_mlp_head_keeps_rollout_causality_and_gradients():
    """LeWM's ``pred_proj`` head (``projector_dim``): the cached rollout still equals the
    windowed loop and the predictor stays causal (eval mode: BatchNorm's running stats), and
    training reaches every parameter and updates the BatchNorm's statistics."""
    predictor = make_predictor(projector_dim=16)
    latents, actions = torch.randn(4, 6, 10), torch.randn(4, 6, 3)
    loss = (predictor(latents, actions) - torch.randn(4, 6, 10)).square().mean()
    loss.backward()
    for name, param in predictor.named_parameters():
        assert param.grad is not None and param.grad.abs().sum() > 0, name
    assert predictor.projector.net[1].num_batches_tracked == 1
    predictor.eval()
    base = predictor(latents, actions)
    later = latents.clone()
    later[:, 3] += 1.0
    torch.testing.assert_close(predictor(later, actions)[:, :3], base[:, :3], rtol=0, atol=1e-6)
    latent, plan = torch.randn(2, 4, 10), torch.randn(2, 4, 5, 3)
    past_z, past_a = torch.randn(2, 4, 1, 10), torch.randn(2, 4, 1, 3)
    torch.testing.assert_close(
        predictor.rollout_window(latent, plan, past_z, past_a, 3),
        windowed_loop(predictor, latent, plan, past_z, past_a, 3),
    )
