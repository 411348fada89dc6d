"""``tcwm-lewm checkpoint=<a LeWM the reference saved>``: the recipe converts it and evaluates
it with our planner on the env's dataset and protocol, trains nothing, and names a
checkpoint that does not fit the env (skipped without the reference or transformers)."""

import json

import pytest
import torch

from tcwm_rl.recipes import lewm
from tcwm_rl.recipes.config import ConfigError

QUICK = ("eval_only=true", "eval.episodes=2", "eval.num_envs=2", "eval.videos=0")


def save_reference(reference_lewm, folder, block: int) -> None:
    """A reference LeWM at the tiny config's 32 px with ``block``-value action blocks, saved
    as its ``save_pretrained`` does (weights .pt beside config.json)."""
    transformers = pytest.importorskip("transformers")
    model = reference_lewm.build(transformers, image=32, patch=16, width=48, embed=16, block=block)
    folder.mkdir()
    torch.save(model.state_dict(), folder / "weights.pt")
    (folder / "config.json").write_text(json.dumps(reference_lewm.build_config))


def test_a_reference_checkpoint_is_evaluated_and_nothing_trained(
    tmp_path, lewm_cfg, reference_lewm
):
    save_reference(reference_lewm, tmp_path / "ckpt", block=10)  # TwoRoom: 2-D x frame skip 5
    report = lewm.run(lewm_cfg(f"checkpoint={tmp_path / 'ckpt'}", *QUICK))
    assert report["planner"]["episodes"] == 2 and 0 <= report["planner"]["success_rate"] <= 1
    run = tmp_path / "run"
    assert json.loads((run / "eval.json").read_text())["planner"]["episodes"] == 2
    assert not list(run.glob("checkpoint-*"))  # evaluated, not trained


def test_a_checkpoint_of_other_action_blocks_is_named(tmp_path, lewm_cfg, reference_lewm):
    save_reference(reference_lewm, tmp_path / "ckpt", block=8)
    with pytest.raises(ConfigError, match=r"action blocks have 8 values; the dataset's have 10"):
        lewm.run(lewm_cfg(f"checkpoint={tmp_path / 'ckpt'}", *QUICK))


def test_eval_only_without_a_reference_checkpoint_says_what_to_use(tmp_path, lewm_cfg):
    with pytest.raises(ConfigError, match="give checkpoint=PATH.*tcwm-evaluate run=DIR"):
        lewm.run(lewm_cfg("eval_only=true"))
    assert not (tmp_path / "data").exists()  # nothing collected
