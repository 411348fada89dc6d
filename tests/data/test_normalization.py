"""Z-scored action blocks (``ActionNormalizer``): the reference's statistics (stable-worldmodel
0.1.1's ``ZScoreScaler``, compared when installed), the round trip, and training windows
z-scored by the window buffer while its rows stay raw."""

import numpy as np
import pytest
import torch
from tensordict import TensorDict

from tcwm_rl.data import ActionNormalizer, make_window_buffer

FRAME_SKIP, ACTION = 5, 2


def blocks(rows: int = 64, seed: int = 0) -> torch.Tensor:
    """Action blocks ``[rows, FRAME_SKIP * ACTION]`` with unlike means and spreads per dim."""
    g = torch.Generator().manual_seed(seed)
    env_actions = torch.randn(rows * FRAME_SKIP, ACTION, generator=g) * torch.tensor([0.3, 2.0])
    return (env_actions + torch.tensor([0.5, -1.0])).reshape(rows, -1)


def test_statistics_are_the_references_over_every_env_action(reference_file):
    data = blocks()
    data[3, :ACTION] = float("nan")  # an env action with a NaN is left out, as the reference does
    ours = ActionNormalizer.fit(data, FRAME_SKIP)
    # the reference fits its `action` column: one row per env step
    theirs = (
        reference_file("data/normalization.py").ZScoreScaler().fit(data.reshape(-1, ACTION).numpy())
    )
    assert np.allclose(ours.mean.numpy(), theirs.mean[0], rtol=1e-6, atol=1e-7)
    assert np.allclose(ours.std.numpy(), theirs.std[0], rtol=1e-6, atol=1e-7)
    clean = blocks(seed=1)
    z = ours.normalize(clean)
    expected = theirs.transform(clean.reshape(-1, ACTION).numpy()).reshape(clean.shape)
    assert np.allclose(z.numpy(), expected, rtol=1e-5, atol=1e-6)
    assert np.allclose(
        ours.denormalize(z).numpy(),
        theirs.inverse_transform(expected.reshape(-1, ACTION)).reshape(clean.shape),
        atol=1e-5,
    )


def test_statistics_per_env_action_dimension_and_population_std():
    data = blocks()
    env_actions = data.double().reshape(-1, ACTION)
    ours = ActionNormalizer.fit(data, FRAME_SKIP)
    assert torch.allclose(ours.mean.double(), env_actions.mean(0), atol=1e-6)
    assert torch.allclose(ours.std.double(), env_actions.std(0, correction=0), atol=1e-6)
    z = ours.normalize(data).reshape(-1, ACTION)
    assert torch.allclose(z.mean(0), torch.zeros(ACTION), atol=1e-5)
    assert torch.allclose(z.std(0, correction=0), torch.ones(ACTION), atol=1e-5)


def test_round_trip_and_a_constant_dimension():
    normalizer = ActionNormalizer(torch.tensor([0.5, 0.2]), torch.tensor([0.1, 0.0]), FRAME_SKIP)
    z = torch.randn(7, FRAME_SKIP * ACTION)
    back = normalizer.normalize(normalizer.denormalize(z)).reshape(7, FRAME_SKIP, ACTION)
    assert torch.allclose(back[..., 0], z.reshape(7, FRAME_SKIP, ACTION)[..., 0], atol=1e-5)
    assert torch.equal(back[..., 1], torch.zeros(7, FRAME_SKIP))  # std 0: the mean, z 0
    again = ActionNormalizer.from_dict(normalizer.to_dict())
    assert torch.equal(again.mean, normalizer.mean) and torch.equal(again.std, normalizer.std)
    with pytest.raises(ValueError, match="do not match frame_skip 5 x action_dim 2"):
        normalizer.normalize(torch.zeros(3, 4))
    with pytest.raises(ValueError, match="frame_skip"):
        ActionNormalizer.fit(torch.zeros(3, 7), FRAME_SKIP)
    with pytest.raises(ValueError, match="missing"):
        ActionNormalizer.from_dict({"mean": [0.0]})


def test_window_buffer_z_scores_its_samples_and_keeps_its_rows_raw():
    data = blocks(rows=40)
    rows = TensorDict(
        {"episode": torch.arange(40) // 10, "row": torch.arange(40), "action": data.clone()},
        batch_size=[40],
    )
    normalizer = ActionNormalizer.fit(data, FRAME_SKIP)
    buffer = make_window_buffer(rows, window=4, batch_size=3, transform=normalizer)
    batch = buffer.sample()
    assert batch["action"].shape == (3, 4, FRAME_SKIP * ACTION)
    raw = data[batch["row"]]
    assert torch.allclose(batch["action"], normalizer.normalize(raw), atol=1e-6)
    assert not torch.allclose(batch["action"], raw, atol=0.1)
    assert torch.equal(rows["action"], data)  # the stored rows are untouched
