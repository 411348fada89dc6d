"""Damaged checkpoints: every file's digest is checked before anything loads, a damaged
file is a ``CheckpointError`` naming it and the older checkpoint to continue from, and the
run folder keeps ``train.keep_checkpoints`` checkpoints."""

import json
import re
import shutil
from pathlib import Path

import pytest
import torch
from omegaconf import OmegaConf
from tensordict import TensorDict

from tcwm_rl.data import make_replay_buffer
from tcwm_rl.loops import (
    CheckpointError,
    OnlineLoop,
    OnlineLoopConfig,
    TDMPCUpdater,
    load_checkpoint,
)
from tcwm_rl.loops.checkpoint import RunCheckpoint
from tcwm_rl.objectives import TDMPCLoss
from tcwm_rl.recipes.goal import offline_loop_config

META = {"recipe": "test", "env": "dmc/cartpole-swingup"}
CONFIGS = Path(__file__).parents[2] / "tcwm_rl" / "configs"


def run_checkpoint(run_dir: Path, seed: int, keep: int = 2) -> RunCheckpoint:
    """A run's checkpoints of a 64x64 linear model (its weight file: 16 KB) and a replay
    buffer of 200 steps, both drawn from ``seed``."""
    torch.manual_seed(seed)
    buffer = make_replay_buffer(500, slice_len=3, batch_size=4)
    traj_ids = torch.arange(40).repeat_interleave(5)
    rows = {"observation": torch.randn(200, 5), ("collector", "traj_ids"): traj_ids}
    buffer.extend(TensorDict(rows, batch_size=[200]))
    model = torch.nn.Linear(64, 64)
    return RunCheckpoint(run_dir, META, keep, model=model, replay_buffer=buffer)


def weights(checkpoints: RunCheckpoint) -> torch.Tensor:
    return checkpoints.checkpoint.components["model"].weight.detach().clone()


def observations(checkpoints: RunCheckpoint) -> torch.Tensor:
    return checkpoints.checkpoint.components["replay_buffer"][:]["observation"].clone()


def snapshot(folder: Path) -> dict[str, bytes]:
    """Every file under ``folder`` (names and bytes), to show that nothing changed."""
    return {
        p.relative_to(folder).as_posix(): p.read_bytes() for p in folder.rglob("*") if p.is_file()
    }


def component_file(checkpoint: Path, component: str, name: str) -> Path:
    """The file ``name`` in the folder of ``component`` of ``checkpoint``."""
    record = json.loads((checkpoint / "manifest.json").read_text())["components"][component]
    return checkpoint / record["path"] / name


def damage(file: Path, how: str) -> None:
    """Garble 8 bytes in the middle of ``file``, cut it to half or delete it."""
    data = bytearray(file.read_bytes())
    if how == "garbled":
        middle = len(data) // 2
        data[middle : middle + 8] = bytes(b ^ 0xFF for b in data[middle : middle + 8])
        file.write_bytes(bytes(data))
    elif how == "truncated":
        file.write_bytes(bytes(data[: len(data) // 2]))
    else:
        file.unlink()


@pytest.fixture
def two_saves(tmp_path):
    """A run folder with the checkpoints of step 6 and step 7 (other weights and rows)."""
    first = run_checkpoint(tmp_path, seed=0)
    first.save(6)
    second = run_checkpoint(tmp_path, seed=1)
    newest = second.save(7)
    return first, second, newest


TARGETS = {
    "model weight": lambda cp: component_file(cp, "model", "state/tensor_00000000.memmap"),
    "buffer rows": lambda cp: component_file(cp, "replay_buffer", "storage/observation.memmap"),
    "manifest": lambda cp: cp / "manifest.json",
    "digests": lambda cp: cp / "digests.json",
}


@pytest.mark.parametrize("how", ["garbled", "truncated", "missing"])
@pytest.mark.parametrize("target", list(TARGETS))
def test_a_damaged_file_is_named_nothing_changes_and_the_previous_checkpoint_loads(
    tmp_path, two_saves, target, how
):
    first, _, newest = two_saves
    file = TARGETS[target](newest)
    damage(file, how)
    before = snapshot(tmp_path)
    fresh = run_checkpoint(tmp_path, seed=2)  # other weights and rows, to restore into
    fresh_weights, fresh_rows = weights(fresh), observations(fresh)
    with pytest.raises(CheckpointError) as err:
        fresh.load()
    message = str(err.value)
    assert f"checkpoint '{newest}' is damaged: " in message
    assert file.name in message  # the damaged file, by its path in the checkpoint
    assert re.search(
        r"previous checkpoint '.*checkpoint-000000000000' \(step 6\) checks out", message
    )
    with pytest.raises(CheckpointError, match=re.escape(file.name)):
        load_checkpoint(tmp_path, META)  # the reader of eval_only and tcwm-evaluate
    assert snapshot(tmp_path) == before  # the failed loads wrote nothing
    assert torch.equal(weights(fresh), fresh_weights)  # and restored nothing
    assert torch.equal(observations(fresh), fresh_rows)

    # the advice: move the damaged checkpoint aside and run again
    source, aside = re.search(r"mv '([^']+)' '([^']+)'", message).groups()
    shutil.move(source, aside)
    assert fresh.load() == 6
    assert torch.equal(weights(fresh), weights(first))
    assert torch.equal(observations(fresh), observations(first))
    fresh.save(8)  # the run goes on beside the damaged folder, which stays as it was
    assert sorted(p.name for p in tmp_path.iterdir()) == [
        "checkpoint-000000000000",
        "checkpoint-000000000001",
        "damaged-checkpoint-000000000001",
    ]
    assert load_checkpoint(tmp_path, META)["model"]["weight"].equal(weights(first))


def test_a_damaged_checkpoint_without_an_older_one_says_to_start_anew(tmp_path):
    newest = run_checkpoint(tmp_path, seed=0, keep=1).save(6)
    damage(component_file(newest, "model", "state/tensor_00000000.memmap"), "garbled")
    with pytest.raises(
        CheckpointError,
        match=r"tensor_00000000.memmap' does not match the SHA-256 digest.*No older checkpoint "
        r"in .* checks out: start a new run",
    ):
        run_checkpoint(tmp_path, seed=1).load()


def test_the_offered_checkpoint_is_the_newest_older_one_that_checks_out(tmp_path):
    checkpoints = run_checkpoint(tmp_path, seed=0, keep=3)
    paths = [checkpoints.save(step) for step in (5, 6, 7)]
    damage(component_file(paths[2], "replay_buffer", "storage/observation.memmap"), "truncated")
    damage(component_file(paths[1], "model", "state/tensor_00000000.memmap"), "garbled")
    with pytest.raises(
        CheckpointError, match=r"observation.memmap' has \d+ bytes, \d+ were written"
    ):
        load_checkpoint(tmp_path, META)
    with pytest.raises(
        CheckpointError, match=rf"previous checkpoint '{re.escape(str(paths[0]))}' \(step 5\)"
    ):
        load_checkpoint(tmp_path, META)


@pytest.mark.parametrize("keep", [1, 2])
def test_keep_checkpoints_keeps_the_newest(tmp_path, keep):
    checkpoints = run_checkpoint(tmp_path, seed=0, keep=keep)
    paths = [checkpoints.save(step) for step in range(4)]
    assert sorted(tmp_path.iterdir()) == paths[-keep:]
    assert checkpoints.load() == 3


def test_keep_checkpoints_below_one_is_refused(tmp_path):
    with pytest.raises(ValueError, match=r"train.keep_checkpoints=0: .* integer >= 1"):
        run_checkpoint(tmp_path, seed=0, keep=0)
    assert not any(tmp_path.iterdir())


def test_the_recipes_keep_two_checkpoints_and_pass_the_setting_on(tmp_path, lewm_cfg, tiny_wm):
    for recipe in ("tdmpc", "lewm", "tcwm"):
        assert OmegaConf.load(CONFIGS / recipe / "config.yaml").train.keep_checkpoints == 2
    assert offline_loop_config(lewm_cfg("train.keep_checkpoints=3")).keep_checkpoints == 3
    config = OnlineLoopConfig(
        total_steps=10,
        action_repeat=1,
        max_episode_steps=10,
        seed_steps=1,
        pretrain_updates=1,
        keep_checkpoints=3,
    )
    buffer = make_replay_buffer(10, slice_len=3, batch_size=1)
    updater = TDMPCUpdater(TDMPCLoss(tiny_wm))
    loop = OnlineLoop(None, None, None, buffer, updater, None, tmp_path, config, META)
    assert loop.checkpoints.rotation.keep_last == 3


def test_a_checkpoint_written_before_digests_still_loads(tmp_path):
    """As written before digests: no digests.json, no ``digests`` in the manifest."""
    saved = run_checkpoint(tmp_path, seed=0)
    path = saved.save(6)
    (path / "digests.json").unlink()
    manifest = json.loads((path / "manifest.json").read_text())
    del manifest["metadata"]["digests"]
    (path / "manifest.json").write_text(json.dumps(manifest))
    fresh = run_checkpoint(tmp_path, seed=1)
    with pytest.warns(UserWarning, match="without file digests"):
        assert fresh.load() == 6
    assert torch.equal(weights(fresh), weights(saved))
    with pytest.warns(UserWarning, match="without file digests"):
        assert load_checkpoint(tmp_path, META)["model"]["weight"].equal(weights(saved))
