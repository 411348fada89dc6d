"""``tcwm_rl.convert.from_lewm`` against stable-worldmodel 0.1.1's own LeWM code (skipped when
the reference, einops or transformers is not installed): a reference ``LeWM`` with its
HuggingFace ViT, ``Predictor``, ``Embedder`` and ``MLP`` projectors, every weight and
BatchNorm statistic randomised (AdaLN-zero's zero gates would hide the blocks), is converted
into our ``LatentWorldModel``; both then give the same embeddings, predictions, rollouts,
CEM costs, CEM plan and training loss and step, to 1e-5 in fp32."""

from types import SimpleNamespace

import pytest
import torch
from gymnasium.spaces import Box
from tensordict import TensorDict
from torch import nn

from tcwm_rl.convert import (
    CheckpointMismatchError,
    from_lewm,
    lewm_model_size,
    load_lewm_checkpoint,
)
from tcwm_rl.objectives import JEPALoss
from tcwm_rl.objectives.sigreg import SIGReg
from tcwm_rl.planners import GoalLatentCost, LatentMPC

IMAGE, PATCH, WIDTH, EMBED, BLOCK, HISTORY = 28, 14, 48, 32, 10, 3
MEAN, STD = torch.tensor([0.485, 0.456, 0.406]), torch.tensor([0.229, 0.224, 0.225])
TOL = dict(atol=1e-5, rtol=1e-5)


@pytest.fixture(scope="module")
def transformers():
    return pytest.importorskip("transformers")


def build_reference(ref, transformers, seed: int = 0) -> nn.Module:
    """The small reference LeWM of this file's sizes, every tensor randomised."""
    return ref.build(
        transformers, image=IMAGE, patch=PATCH, width=WIDTH, embed=EMBED, block=BLOCK, seed=seed
    )


def reference_pixels(pixels: torch.Tensor) -> torch.Tensor:
    """The reference's ToImage transform: uint8 -> [0, 1] -> ImageNet mean / std."""
    x = pixels.float() / 255
    return (x - MEAN.view(3, 1, 1)) / STD.view(3, 1, 1)


def frames(*lead: int, seed: int = 1) -> torch.Tensor:
    generator = torch.Generator().manual_seed(seed)
    return torch.randint(0, 256, (*lead, 3, IMAGE, IMAGE), dtype=torch.uint8, generator=generator)


@pytest.fixture(scope="module")
def pair(reference_lewm, transformers):
    reference = build_reference(reference_lewm, transformers)
    ours = from_lewm(reference.state_dict(), config=reference_lewm.build_config).eval()
    return reference, ours


def test_the_size_comes_from_the_state_dict(reference_lewm, transformers):
    sd = build_reference(reference_lewm, transformers).state_dict()
    size, action_dim = lewm_model_size(sd, reference_lewm.build_config)
    assert action_dim == BLOCK and size.history == HISTORY and size.latent_dim == EMBED
    assert (size.backbone_dim, size.vit_depth, size.vit_patch, size.image_size) == (48, 2, 14, 28)
    assert (size.predictor_depth, size.predictor_heads, size.predictor_mlp_dim) == (2, 4, 64)
    assert size.projector_dim == 64 and size.predictor_projector_dim == 64
    assert size.action_smoothed_dim == 10 and size.action_mlp_scale == 4


TRANSFORMERS_4 = {  # transformers 5 ViT names -> transformers 4's (the released checkpoints')
    "encoder.layers.": "encoder.encoder.layer.",
    ".attention.q_proj.": ".attention.attention.query.",
    ".attention.k_proj.": ".attention.attention.key.",
    ".attention.v_proj.": ".attention.attention.value.",
    ".attention.o_proj.": ".attention.output.dense.",
    ".mlp.fc1.": ".intermediate.dense.",
    ".mlp.fc2.": ".output.dense.",
}


def test_transformers_4_key_names_load_alike(pair, reference_lewm):
    reference, ours = pair
    older = {}
    for key, value in reference.state_dict().items():
        for new, old in TRANSFORMERS_4.items():
            key = key.replace(new, old)
        older[key] = value
    assert any(k.startswith("encoder.encoder.layer.0.attention.attention.query") for k in older)
    loaded = from_lewm(older, config=reference_lewm.build_config).state_dict()
    for key, value in ours.state_dict().items():
        torch.testing.assert_close(loaded[key], value, atol=0, rtol=0)


def test_embeddings_equal_the_reference(pair):
    reference, ours = pair
    pixels = frames(4, 2)
    with torch.no_grad():
        theirs = reference.encode({"pixels": reference_pixels(pixels)})["emb"]
        torch.testing.assert_close(ours.encode_obs(pixels), theirs, **TOL)


def test_predictions_and_rollouts_equal_the_reference(pair):
    reference, ours = pair
    generator = torch.Generator().manual_seed(2)
    emb = torch.randn(4, HISTORY, EMBED, generator=generator)
    actions = torch.randn(4, HISTORY, BLOCK, generator=generator)
    with torch.no_grad():
        theirs = reference.predict(emb, reference.action_encoder(actions))
        torch.testing.assert_close(ours.dynamics.module(emb, actions), theirs, **TOL)
        # rollouts of 6 candidates over 5 blocks, from one observed frame and from two
        candidates = torch.randn(2, 6, 5, BLOCK, generator=generator)
        for observed in (1, 2):
            pixels = frames(2, observed, seed=observed)
            info = {"pixels": reference_pixels(pixels).unsqueeze(1).expand(-1, 6, -1, -1, -1, -1)}
            theirs = reference.rollout(info, candidates)["predicted_emb"][:, :, observed - 1 :]
            z = ours.encode_obs(pixels).unsqueeze(1).expand(-1, 6, -1, -1)  # [2, 6, k, Z]
            past = (
                (z[:, :, :-1], candidates[:, :, : observed - 1]) if observed > 1 else (None, None)
            )
            mine = ours.rollout(z[:, :, -1], candidates[:, :, observed - 1 :], *past)
            torch.testing.assert_close(mine, theirs, **TOL)


def test_cem_costs_equal_the_reference(pair):
    """``LeWM.get_cost`` scores one env's candidates per call (its solver's batch_size is 1:
    the goal embedding broadcasts over the candidates only then)."""
    reference, ours = pair
    candidates = torch.randn(1, 6, 5, BLOCK, generator=torch.Generator().manual_seed(3))
    pixels, goal = frames(1, seed=4), frames(1, seed=5)
    info = {
        "pixels": reference_pixels(pixels)[:, None, None].expand(-1, 6, 1, -1, -1, -1),
        "goal": reference_pixels(goal)[:, None, None].expand(-1, 6, 1, -1, -1, -1),
        "action": torch.zeros(1, 6, 1, BLOCK),
    }
    with torch.no_grad():
        theirs = reference.get_cost(info, candidates)
        latents = ours.rollout(ours.encode_obs(pixels).unsqueeze(1).expand(-1, 6, -1), candidates)
        goal_latent = ours.encode_obs(goal).unsqueeze(1).expand(-1, 6, -1)
        td = TensorDict({"latent": latents, "goal_latent": goal_latent}, [1, 6])
        torch.testing.assert_close(GoalLatentCost()(td)["cost"], theirs, **TOL)


def test_a_cem_plan_equals_the_reference_solvers(pair, reference_cem_solver):
    reference, ours = pair
    envs, horizon, seed = 1, 5, 7  # the solver plans env by env (batch_size 1, as get_cost needs)
    cem = dict(num_samples=40, topk=6, n_steps=4)
    solver = reference_cem_solver(
        reference, batch_size=envs, var_scale=1.0, device="cpu", seed=seed, **cem
    )
    solver.configure(
        action_space=Box(-1.0, 1.0, shape=(envs, 2)),
        n_envs=envs,
        config=SimpleNamespace(horizon=horizon, action_block=5),
    )
    pixels, goal = frames(envs, seed=8), frames(envs, seed=9)
    info = {
        "pixels": reference_pixels(pixels).unsqueeze(1),
        "goal": reference_pixels(goal).unsqueeze(1),
        "action": torch.zeros(envs, 1, BLOCK),
    }
    theirs = solver.solve(info)["actions"]
    planner = LatentMPC(
        ours,
        GoalLatentCost(),
        BLOCK,
        horizon=horizon,
        goal_keys={"pixels": "goal_pixels"},
        schedule="cem",
        num_samples=cem["num_samples"],
        num_elites=cem["topk"],
        iterations=cem["n_steps"],
        max_std=1.0,
        num_policy_samples=0,
        mean_candidate=True,
        unbiased_std=True,
        clamp_std=False,
        clamp_actions=False,
    )
    torch.manual_seed(seed)  # the solver's own generator, seeded alike, draws the same noise
    action = planner(TensorDict({"pixels": pixels, "goal_pixels": goal}, [envs]))["action"]
    torch.testing.assert_close(planner.warm_start_mean, theirs, **TOL)
    torch.testing.assert_close(action, theirs[:, 0], **TOL)


def test_one_training_step_equals_the_reference(reference_lewm, transformers):
    """The reference's ``lejepa_forward`` (scripts/train/lewm.py) against ``JEPALoss`` with
    the same SIGReg directions (one seed), in train mode (BatchNorm on the batch): the same
    loss terms and the same gradient for every weight (the optimiser is torch's AdamW on
    both sides)."""
    reference = build_reference(reference_lewm, transformers).train()
    ours = from_lewm(reference.state_dict(), config=reference_lewm.build_config).train()
    pixels = frames(6, HISTORY + 1, seed=10)
    actions = torch.randn(6, HISTORY + 1, BLOCK, generator=torch.Generator().manual_seed(11))
    sigreg_weight = 0.09

    info = reference.encode({"pixels": reference_pixels(pixels), "action": actions})
    pred = reference.predict(info["emb"][:, :HISTORY], info["act_emb"][:, :HISTORY])
    pred_loss = (pred - info["emb"][:, 1:]).pow(2).mean()
    torch.manual_seed(12)
    sigreg = reference_lewm.SIGReg(knots=17, num_proj=1024)(info["emb"].transpose(0, 1))
    theirs = pred_loss + sigreg_weight * sigreg

    loss = JEPALoss(ours, sigreg=SIGReg(1024, 17), sigreg_weight=sigreg_weight)
    torch.manual_seed(12)
    out = loss(TensorDict({"pixels": pixels, "action": actions}, [6, HISTORY + 1]))
    torch.testing.assert_close(out["loss_pred"], pred_loss, **TOL)
    torch.testing.assert_close(out["loss_sigreg"], sigreg_weight * sigreg, **TOL)

    theirs.backward()
    (out["loss_pred"] + out["loss_sigreg"]).backward()
    # the reference's gradients, mapped to our parameters by the converter itself
    named = dict(reference.named_parameters())
    grads = {k: named[k].grad if k in named else v for k, v in reference.state_dict().items()}
    expected = from_lewm(grads, config=reference_lewm.build_config).state_dict()
    for key, param in ours.named_parameters():
        # atol: a few parameters' true gradient is 0 (key biases under softmax, shifts
        # before a train-mode BatchNorm); both sides give float noise of ~1e-9 there
        torch.testing.assert_close(param.grad, expected[key], atol=1e-6, rtol=1e-4, msg=key)


def test_checkpoint_files_load_and_bad_state_dicts_are_named(
    reference_lewm, transformers, tmp_path
):
    reference = build_reference(reference_lewm, transformers)
    folder = tmp_path / "lewm"
    folder.mkdir()
    torch.save(reference.state_dict(), folder / "weights_epoch_1.pt")
    (folder / "config.json").write_text(
        '{"encoder": {"num_attention_heads": 3}, "predictor": {"heads": 4, "dim_head": 8}}'
    )
    state_dict, config = load_lewm_checkpoint(folder)
    assert config["predictor"]["heads"] == 4
    model = from_lewm(state_dict, config=config)
    assert lewm_model_size(state_dict, config)[0].predictor_dropout == 0.1  # the reference's
    sd = dict(state_dict)
    sd.pop("pred_proj.net.3.bias")
    sd["predictor.extra.weight"] = torch.zeros(2)
    sd["action_encoder.embed.2.weight"] = torch.zeros(EMBED, 7)
    with pytest.raises(CheckpointMismatchError) as err:
        from_lewm(sd, model)
    message = str(err.value)
    assert (
        f"missing pred_proj.net.3.bias (for dynamics.module.projector.net.3.bias, shape ({EMBED},))"
        in message
    )
    assert "extra predictor.extra.weight (2,)" in message
    assert f"dynamics.module.action_embed.mlp.2.weight: expected shape ({EMBED}, 128)" in message
    with pytest.raises(
        CheckpointMismatchError, match="not a LeWM state dict: no predictor.pos_embedding"
    ):
        from_lewm({k: v for k, v in state_dict.items() if not k.startswith("predictor.")})
    (folder / "weights_epoch_2.pt").write_bytes(b"")
    with pytest.raises(FileNotFoundError, match="expected one .pt file"):
        load_lewm_checkpoint(folder)
