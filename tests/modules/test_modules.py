import pytest
import torch

from tcwm_rl.modules import (
    EnsembleLinear,
    LatentActionMLP,
    QEnsemble,
    SimNorm,
    SparseDropout,
    TanhGaussianPolicy,
    TwoHot,
    mlp,
)
from tcwm_rl.modules.ensemble import pair_logits


def test_mlp_blocks_are_linear_layernorm_mish():
    net = mlp(4, [8, 8], 3)
    kinds = [type(m).__name__ for m in net.modules()]
    assert (
        kinds.count("Linear") == 3 and kinds.count("LayerNorm") == 2 and kinds.count("Mish") == 2
    )  # tcwm_rl.modules.Mish
    assert net(torch.randn(7, 4)).shape == (7, 3)


def test_simnorm_groups_sum_to_one_and_reject_bad_width():
    x = torch.randn(4, 3, 24) * 5
    y = SimNorm(8)(x)
    sums = y.unflatten(-1, (3, 8)).sum(-1)
    assert torch.allclose(sums, torch.ones_like(sums), atol=1e-6)
    assert (y >= 0).all()
    with pytest.raises(ValueError, match="multiple of group_size=8"):
        SimNorm(8)(torch.randn(2, 10))


def test_simnorm_matches_the_grouped_softmax_and_its_gradient():
    x = (torch.randn(5, 2, 24) * 30).requires_grad_()  # large logits: the max subtraction
    ref_x = x.detach().clone().requires_grad_()
    y = SimNorm(8)(x)
    ref = torch.softmax(ref_x.unflatten(-1, (3, 8)), -1).flatten(-2)
    assert torch.allclose(y, ref, atol=1e-6)
    grad = torch.randn_like(y)
    y.backward(grad)
    ref.backward(grad)
    assert torch.allclose(x.grad, ref_x.grad, atol=1e-6)


def test_sparse_dropout_drops_each_element_with_probability_p_and_scales_the_rest():
    torch.manual_seed(0)
    drop = SparseDropout(0.05)
    x = torch.ones(2000, 50, requires_grad=True)
    y = drop(x)
    kept = y.detach() != 0
    assert torch.allclose(y.detach()[kept], torch.full_like(y.detach()[kept], 1 / 0.95))
    rate = 1 - kept.float().mean()
    assert abs(rate - 0.05) < 4 * (0.05 * 0.95 / x.numel()) ** 0.5
    per_column = 1 - kept.float().mean(0)  # no position is favoured
    assert (per_column - 0.05).abs().max() < 5 * (0.05 * 0.95 / 2000) ** 0.5
    y.sum().backward()
    assert torch.equal(x.grad != 0, kept)
    assert torch.equal(drop.eval()(x), x)
    wide = SparseDropout(0.5)(torch.ones(1000, 100))  # torch's own dropout from p = 0.3
    assert abs((wide == 0).float().mean() - 0.5) < 0.01
    with pytest.raises(ValueError, match="p must be in"):
        SparseDropout(1.0)


def test_two_hot_round_trip_and_cross_entropy_minimum():
    th = TwoHot(101, -10, 10)
    values = torch.tensor([[-300.0], [-1.5], [0.0], [0.37], [12.0], [900.0]])
    encoded = th.encode(values)
    assert encoded.shape == (6, 101)
    assert torch.allclose(encoded.sum(-1), torch.ones(6))
    assert (encoded > 0).sum(-1).le(2).all()
    decoded = th.decode(encoded.clamp_min(1e-30).log())
    assert torch.allclose(decoded, values, rtol=1e-4, atol=1e-4)
    exact = th.cross_entropy(encoded.clamp_min(1e-30).log(), values)
    other = th.cross_entropy(torch.zeros(6, 101), values)
    assert (exact < other).all()


def test_q_ensemble_batched_equals_per_member_evaluation():
    torch.manual_seed(0)
    q = QEnsemble(16, 3, [32, 32], num_q=5, num_bins=11).eval()
    for layer in q.net:  # the head is zero-initialised: randomise it so outputs differ
        if isinstance(layer, EnsembleLinear):
            torch.nn.init.normal_(layer.weight, std=0.3)
            torch.nn.init.normal_(layer.bias, std=0.3)
    z, a = torch.randn(4, 6, 16), torch.randn(4, 6, 3)
    logits = q(z, a)
    assert logits.shape == (4, 6, 5, 11)
    x = torch.cat([z, a], -1)
    for i in range(5):
        expected = q.member(i).eval()(x)
        assert torch.allclose(logits[..., i, :], expected, atol=1e-5)
    assert not torch.allclose(logits[..., 0, :], logits[..., 1, :])


def test_q_ensemble_members_run_only_the_chosen_ones():
    torch.manual_seed(0)
    q = QEnsemble(16, 3, [32, 32], num_q=5, num_bins=11).eval()
    for layer in q.net:
        if isinstance(layer, EnsembleLinear):
            torch.nn.init.normal_(layer.weight, std=0.3)
            torch.nn.init.normal_(layer.bias, std=0.3)
    z, a = torch.randn(4, 6, 16), torch.randn(4, 6, 3)
    members = torch.tensor([3, 1])
    sub = q(z, a, members)
    assert sub.shape == (4, 6, 2, 11)
    assert torch.allclose(sub, q(z, a)[..., [3, 1], :], atol=1e-6)
    draws = {tuple(q.draw_pair().tolist()) for _ in range(50)}
    assert all(len(set(d)) == 2 and all(0 <= i < 5 for i in d) for d in draws)
    assert len(draws) > 5  # drawn anew each call
    assert QEnsemble(8, 2, [16], num_q=2).draw_pair() is None  # two members: both run
    torch.manual_seed(7)
    pair = pair_logits(q, z, a)
    torch.manual_seed(7)
    drawn = q.draw_pair()
    assert pair.shape == (4, 6, 2, 11) and torch.allclose(pair, q(z, a)[..., drawn, :], atol=1e-6)


def test_q_ensemble_head_starts_at_zero_and_gets_gradients():
    q = QEnsemble(8, 2, [16], num_q=2, num_bins=5)
    out = q(torch.randn(3, 8), torch.randn(3, 2))
    assert torch.all(out == 0)
    out.sum().backward()
    assert all(p.grad is not None for p in q.parameters())
    with pytest.raises(ValueError, match="num_q >= 2"):
        QEnsemble(8, 2, [16], num_q=1)


def test_policy_actions_are_bounded_with_finite_log_prob():
    torch.manual_seed(0)
    pi = TanhGaussianPolicy(8, 3, [16])
    z = torch.randn(50, 8)
    action, mean, log_std, log_prob, gaussian_log_prob = pi(z)
    assert action.shape == (50, 3) and log_prob.shape == gaussian_log_prob.shape == (50, 1)
    assert action.abs().le(1).all() and torch.isfinite(log_prob).all()
    assert log_std.ge(-10).all() and log_std.le(2).all()
    # the tanh correction -sum log(1 - a^2) is >= 0: squashing concentrates the density
    correction = -torch.log(1 - action.pow(2) + 1e-6).sum(-1, keepdim=True)
    torch.testing.assert_close(log_prob, gaussian_log_prob + correction, atol=1e-4, rtol=0)
    assert (log_prob >= gaussian_log_prob).all()
    det, det_mean, _, _, _ = pi(z, deterministic=True)
    assert torch.allclose(det, det_mean)
    assert not torch.allclose(action, det)


def test_latent_action_mlp_concatenates_inputs():
    net = LatentActionMLP(6, 2, [8], 6, SimNorm(3))
    assert net(torch.randn(4, 5, 6), torch.randn(4, 5, 2)).shape == (4, 5, 6)


def test_mish_matches_torch_mish_and_its_gradient():
    from tcwm_rl.modules import Mish

    x = torch.linspace(-30, 30, 1001, requires_grad=True)
    y = Mish()(x)
    ref_x = x.detach().clone().requires_grad_()
    ref = torch.nn.functional.mish(ref_x)
    assert torch.allclose(y, ref, atol=1e-6)
    y.sum().backward()
    ref.sum().backward()
    assert torch.allclose(x.grad, ref_x.grad, atol=1e-5)
    with torch.no_grad():  # the in-place path, at both ends of the range and in float16
        wide = torch.cat([x.detach(), torch.tensor([-1e4, -100.0, 100.0, 1e4])])
        before = wide.clone()
        assert torch.allclose(Mish()(wide), torch.nn.functional.mish(wide), atol=1e-6)
        assert torch.equal(wide, before)  # the in-place ops left the input alone
        half = Mish()(wide.half())
        assert torch.isfinite(half).all()
        assert torch.allclose(half.float(), torch.nn.functional.mish(wide), atol=1e-2, rtol=1e-3)
