import math
from pathlib import Path

import pytest
import torch
import torch.multiprocessing as mp
from torch import distributed as dist

from tcwm_rl.objectives import SIGReg


def null_expectation(sigreg: SIGReg) -> float:
    """E[SIGReg] for an N(0, I) batch: E|phi_N(t) - phi(t)|^2 = (1 - exp(-t^2)) / N per knot,
    so the N-scaled statistic has mean sum_k w_k (1 - exp(-t_k^2)) (~1.05), whatever N."""
    return float((sigreg.weights * (1 - torch.exp(-sigreg.knots.square()))).sum())


def test_null_expectation_matches_formula():
    assert null_expectation(SIGReg()) == pytest.approx(1.0525, abs=1e-3)


def test_gaussian_batch_is_near_null_and_degenerate_batches_are_far():
    torch.manual_seed(0)
    sigreg = SIGReg(num_projections=512)
    null = null_expectation(sigreg)
    n, d = 2048, 64
    gauss = torch.randn(n, d)
    low_rank = torch.randn(n, 2) @ torch.randn(2, d)
    batches = {
        "collapsed": torch.full((n, d), 0.5),
        "low_rank": low_rank / low_rank.std(0),  # rank 2, unit variance per coordinate
        "shifted": gauss + 3.0,
        "wide": gauss * 3.0,
        "narrow": gauss * 0.2,
    }
    # A Gaussian batch fluctuates around `null` (observed 0.95-1.13 over seeds), so 2x `null`
    # is a loose upper bound; every degenerate batch scores > 150x `null` (200 to 3000).
    assert 0.5 * null < sigreg(gauss).item() < 2 * null
    for name, batch in batches.items():
        assert sigreg(batch).item() > 100 * null, name


def test_matches_symmetric_trapezoid_integral_of_the_ecf_error():
    """Independent form: N * trapezoid over [-t_max, t_max] of |ecf - exp(-t^2/2)|^2 e^{-t^2/2}."""
    torch.manual_seed(1)
    x = torch.randn(50, 3, dtype=torch.float64) * 1.5 + 0.3
    sigreg = SIGReg(num_projections=7, num_knots=9, t_max=2.5)
    torch.manual_seed(2)
    value = sigreg(x)
    torch.manual_seed(2)
    directions = torch.randn(3, 7, dtype=torch.float64)
    directions = directions / directions.norm(dim=0)
    t = torch.linspace(-2.5, 2.5, 17, dtype=torch.float64)
    ecf = torch.exp(1j * (x @ directions).unsqueeze(-1) * t).mean(0)  # [M, 2K-1]
    integrand = (ecf - torch.exp(-t.square() / 2)).abs().square() * torch.exp(-t.square() / 2)
    expected = 50 * torch.trapezoid(integrand, t).mean()
    torch.testing.assert_close(value, expected)


def test_time_steps_are_averaged_under_the_same_directions():
    torch.manual_seed(0)
    sigreg = SIGReg(num_projections=64)
    x = torch.randn(128, 4, 16) * torch.tensor([0.5, 1.0, 2.0, 1.0]).view(1, 4, 1)
    torch.manual_seed(7)
    joint = sigreg(x)
    separate = []
    for t in range(4):
        torch.manual_seed(7)
        separate.append(sigreg(x[:, t]))
    torch.testing.assert_close(joint, torch.stack(separate).mean())


def test_directions_are_fresh_on_every_call():
    torch.manual_seed(0)
    sigreg = SIGReg(num_projections=16)
    x = torch.rand(256, 8) ** 3  # skewed, so the statistic depends on the direction
    assert sigreg(x).item() != sigreg(x).item()


def test_gradient_descent_spreads_a_nearly_collapsed_batch():
    torch.manual_seed(0)
    sigreg = SIGReg(num_projections=128)
    x = (0.01 * torch.randn(256, 8)).requires_grad_()
    before = sigreg(x).item()
    optimizer = torch.optim.Adam([x], lr=0.05)
    for _ in range(30):
        optimizer.zero_grad()
        sigreg(x).backward()
        optimizer.step()
    std = x.detach().std(0)
    assert std.min() > 0.3, std  # from 0.01
    assert sigreg(x).item() < before / 10


@pytest.mark.parametrize(
    ("kwargs", "field"),
    [
        ({"num_projections": 0}, "num_projections"),
        ({"num_projections": 2.0}, "num_projections"),
        ({"num_knots": 1}, "num_knots"),
        ({"t_max": 0.0}, "t_max"),
        ({"t_max": math.inf}, "t_max"),
    ],
)
def test_bad_arguments_raise(kwargs: dict, field: str):
    with pytest.raises(ValueError, match=field):
        SIGReg(**kwargs)


@pytest.mark.parametrize("shape", [(16,), (1, 8), (4, 2, 3, 8)])
def test_bad_shapes_raise(shape: tuple[int, ...]):
    with pytest.raises(ValueError, match=r"\[N, D\] or \[N, T, D\]"):
        SIGReg(num_projections=4)(torch.randn(shape))


def _ddp_worker(rank: int, world_size: int, folder: str) -> None:
    # one thread: a forked child must not use the intra-op thread pool its parent may have
    # started (OpenMP's pool does not survive fork: the first matmul would hang)
    torch.set_num_threads(1)
    dist.init_process_group(
        "gloo", init_method=f"file://{folder}/store", rank=rank, world_size=world_size
    )
    torch.manual_seed(0)
    x = torch.randn(12, 2, 5)
    local = x[rank::world_size].clone().requires_grad_()
    torch.manual_seed(100 + rank)  # different RNG states: rank 0's directions must win
    value = SIGReg(num_projections=32)(local)
    value.backward()
    torch.save({"value": value.detach(), "grad": local.grad}, f"{folder}/rank{rank}.pt")
    dist.destroy_process_group()


def test_distributed_statistic_is_that_of_the_global_batch(tmp_path: Path):
    world_size = 2
    # fork: the children inherit the imported modules (spawn re-imports torchrl, ~8 s here)
    mp.start_processes(
        _ddp_worker, args=(world_size, str(tmp_path)), nprocs=world_size, start_method="fork"
    )
    torch.manual_seed(0)
    x = torch.randn(12, 2, 5).requires_grad_()
    torch.manual_seed(100)
    expected = SIGReg(num_projections=32)(x)
    expected.backward()
    for rank in range(world_size):
        result = torch.load(tmp_path / f"rank{rank}.pt")
        torch.testing.assert_close(result["value"], expected.detach())
        # the all-reduce backward sums the ranks' (equal) losses' gradients: DDP's averaging
        # of parameter gradients divides this world_size back out
        torch.testing.assert_close(result["grad"] / world_size, x.grad[rank::world_size])
