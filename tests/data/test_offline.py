"""Offline datasets on disk (tcwm_rl.data.offline) and their collection (tcwm_rl.data.collect,
recipes/collect.py): round trip, determinism, resume after a kill, mismatch errors, window
sampling and the TwoRoom wandering expert."""

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch
from tensordict import TensorDict

import tcwm_rl.data.offline as offline_module
from tcwm_rl.data.collect import (
    TwoRoomWanderingExpert,
    collect_dataset,
    default_dataset_dir,
    get_policy,
)
from tcwm_rl.data.offline import (
    META_FILE,
    STEPS_DIR,
    DatasetError,
    DatasetWriter,
    load_dataset,
    make_window_buffer,
    read_meta,
)
from tcwm_rl.envs.tworoom import TwoRoomEnv
from tcwm_rl.recipes import collect

IMAGE_SIZE = 16
FRAME_SKIP = 5
EPISODES = 5
EPISODE_STEPS = 6
COLLECT = dict(
    env="tworoom",
    episodes=EPISODES,
    episode_steps=EPISODE_STEPS,
    frame_skip=FRAME_SKIP,
    image_size=IMAGE_SIZE,
    seed=7,
    progress=False,
)
ROW_KEYS = {"pixels", "proprio", "state", "action", "episode", "step"}


class SimulatedKill(Exception):
    """Stands in for the process being killed at a chosen point of the collection."""


@pytest.fixture(scope="module")
def reference_dir(tmp_path_factory):
    """Folder A: the dataset of COLLECT collected in one uninterrupted run (do not modify)."""
    path = tmp_path_factory.mktemp("reference") / "data"
    collect_dataset(path, **COLLECT)
    return path


@pytest.fixture(scope="module")
def reference(reference_dir):
    return load_dataset(reference_dir)


def assert_same_rows(dataset, other):
    assert set(dataset.steps.keys()) == set(other.steps.keys()) == ROW_KEYS
    assert dataset.steps.batch_size == other.steps.batch_size
    for key in ROW_KEYS:
        assert torch.equal(dataset.steps[key], other.steps[key]), key


def assert_incomplete(path, num_episodes):
    meta = read_meta(path)
    assert (meta.num_episodes, meta.num_steps) == (num_episodes, num_episodes * EPISODE_STEPS)
    with pytest.raises(DatasetError, match="incomplete"):
        load_dataset(path)


# ---------------------------------------------------------------------------- round trip


def test_round_trip_rows_have_the_documented_layout(reference):
    steps, meta = reference.steps, reference.meta
    assert (meta.num_episodes, meta.num_steps) == (EPISODES, EPISODES * EPISODE_STEPS)
    assert (meta.action_dim, meta.action_low, meta.action_high) == (2, -1.0, 1.0)
    assert meta.policy == "expert"
    assert steps.batch_size == torch.Size([EPISODES * EPISODE_STEPS])
    assert set(steps.keys()) == ROW_KEYS
    expected = {
        "pixels": (torch.uint8, (3, IMAGE_SIZE, IMAGE_SIZE)),
        "proprio": (torch.float32, (2,)),
        "state": (torch.float32, (2,)),
        "action": (torch.float32, (FRAME_SKIP * 2,)),
        "episode": (torch.int64, ()),
        "step": (torch.int64, ()),
    }
    for key, (dtype, shape) in expected.items():
        assert steps[key].dtype == dtype, key
        assert steps[key].shape[1:] == shape, key
    assert steps["action"].abs().max() <= 1.0
    assert torch.equal(steps["proprio"], steps["state"])


def test_round_trip_episodes_are_ordered_and_the_agent_moves(reference):
    for index in range(EPISODES):
        rows = reference.episode(index)
        assert torch.equal(rows["episode"], torch.full((EPISODE_STEPS,), index))
        assert torch.equal(rows["step"], torch.arange(EPISODE_STEPS))
        changed = (rows["pixels"][1:] != rows["pixels"][:1]).flatten(1).any(1)
        assert changed.any(), f"episode {index}: every frame equals the first"


def test_replaying_a_stored_action_block_from_its_state_reaches_the_next_state(reference):
    env = TwoRoomEnv(image_size=IMAGE_SIZE)
    for index in range(EPISODES):
        rows = reference.episode(index)
        for k in range(EPISODE_STEPS - 1):
            obs, _ = env.reset(options={"state": rows["state"][k].numpy()})
            np.testing.assert_array_equal(obs["pixels"].transpose(2, 0, 1), rows["pixels"][k])
            for action in rows["action"][k].numpy().reshape(FRAME_SKIP, 2):
                env.step(action)
            np.testing.assert_allclose(env.get_state(), rows["state"][k + 1], atol=1e-6)


# ---------------------------------------------------------------- determinism and resume


def test_collection_is_deterministic(tmp_path, reference):
    collect_dataset(tmp_path / "again", **COLLECT)
    assert_same_rows(load_dataset(tmp_path / "again"), reference)


def test_resume_after_a_kill_between_episodes_gives_the_uninterrupted_data(
    tmp_path, monkeypatch, reference
):
    path = tmp_path / "killed"
    original_append = DatasetWriter.append

    def append_then_die_before_the_third(writer, episode):
        if writer.meta.num_episodes == 2:
            raise SimulatedKill
        original_append(writer, episode)

    with monkeypatch.context() as patch:
        patch.setattr(DatasetWriter, "append", append_then_die_before_the_third)
        with pytest.raises(SimulatedKill):
            collect_dataset(path, **COLLECT)
    assert_incomplete(path, num_episodes=2)

    meta = collect_dataset(path, **COLLECT)
    assert meta.complete
    resumed = load_dataset(path)
    assert resumed.meta == reference.meta
    assert_same_rows(resumed, reference)


def test_worker_processes_collect_the_dataset_one_process_does(tmp_path, reference):
    meta = collect_dataset(tmp_path / "workers", **COLLECT, workers=2)
    assert meta.complete and meta.num_episodes == EPISODES
    assert_same_rows(load_dataset(tmp_path / "workers"), reference)


def _children(pid: int) -> list[int]:
    children = Path(f"/proc/{pid}/task/{pid}/children").read_text().split()
    return [int(c) for c in children]


# The collecting process, held after its second episode is appended until `go` exists, so a
# worker dies mid-collection however fast the machine collects the rest.
_HELD_COLLECTION = """
import json, sys, time
from pathlib import Path
from tcwm_rl.data.collect import collect_dataset
from tcwm_rl.data.offline import DatasetWriter

path, settings, held, go = sys.argv[1], json.loads(sys.argv[2]), Path(sys.argv[3]), Path(sys.argv[4])
append = DatasetWriter.append

def append_then_hold(writer, episode):
    append(writer, episode)
    if writer.meta.num_episodes == 2:
        held.touch()
        while not go.exists():
            time.sleep(0.01)

DatasetWriter.append = append_then_hold
collect_dataset(path, **settings, workers=2)
"""


@pytest.mark.slow
def test_a_killed_worker_loses_only_episodes_in_flight(tmp_path):
    """SIGKILL one worker mid-collection: a named error, the episodes appended before it
    kept whole, and the same command completes the dataset one process collects."""
    settings = {**COLLECT, "episodes": 60}
    path, held, go = tmp_path / "killed", tmp_path / "held", tmp_path / "go"
    proc = subprocess.Popen(
        [sys.executable, "-c", _HELD_COLLECTION, str(path), json.dumps(settings), held, go],
        stderr=subprocess.PIPE,
        text=True,
    )
    deadline = time.monotonic() + 120
    while not held.exists():
        assert proc.poll() is None and time.monotonic() < deadline, proc.stderr.read()
        time.sleep(0.01)
    workers = [
        c
        for c in _children(proc.pid)
        if "resource_tracker" not in Path(f"/proc/{c}/cmdline").read_text()
    ]
    assert len(workers) == 2
    os.kill(workers[0], signal.SIGKILL)
    go.touch()
    _, err = proc.communicate(timeout=120)
    assert proc.returncode != 0 and "a collection worker died" in err
    written = read_meta(path).num_episodes
    assert 2 <= written < 60
    assert_incomplete(path, num_episodes=written)
    collect_dataset(path, **settings, workers=2)
    collect_dataset(tmp_path / "one", **settings)
    assert_same_rows(load_dataset(path), load_dataset(tmp_path / "one"))


def _die_after_writing_rows(monkeypatch):
    """The third episode's rows reach disk, then the process dies before meta.json is saved."""
    original_write = offline_module.write_json_atomic

    def write_unless_third_episode(path, payload):
        if payload["num_episodes"] == 3:
            raise SimulatedKill
        original_write(path, payload)

    monkeypatch.setattr(offline_module, "write_json_atomic", write_unless_third_episode)


def _die_after_writing_half_the_rows(monkeypatch):
    """The process dies halfway through writing the third episode's rows."""
    original_append = DatasetWriter.append

    def append_half_of_the_third(writer, episode):
        if writer.meta.num_episodes == 2:
            start, half = writer.meta.num_steps, episode.shape[0] // 2
            writer.steps[start : start + half] = episode[:half]
            raise SimulatedKill
        original_append(writer, episode)

    monkeypatch.setattr(DatasetWriter, "append", append_half_of_the_third)


@pytest.mark.parametrize("kill", [_die_after_writing_rows, _die_after_writing_half_the_rows])
def test_a_kill_inside_an_episode_write_counts_only_complete_episodes(
    tmp_path, monkeypatch, reference, kill
):
    path = tmp_path / "killed"
    with monkeypatch.context() as patch:
        kill(patch)
        with pytest.raises(SimulatedKill):
            collect_dataset(path, **COLLECT)
    assert_incomplete(path, num_episodes=2)
    on_disk = TensorDict.load_memmap(path / STEPS_DIR)
    assert on_disk["episode"][2 * EPISODE_STEPS] == 2  # the kill did hit the third write

    collect_dataset(path, **COLLECT)
    assert_same_rows(load_dataset(path), reference)


# ---------------------------------------------------------------------------- mismatches


@pytest.mark.parametrize(
    ("field", "wanted", "have"),
    [("env", "pusht", "tworoom"), ("image_size", 64, IMAGE_SIZE), ("frame_skip", 3, FRAME_SKIP)],
)
def test_load_with_a_mismatching_expectation_names_the_field_and_both_values(
    reference_dir, field, wanted, have
):
    with pytest.raises(DatasetError) as error:
        load_dataset(reference_dir, expect={field: wanted})
    assert f"{field}={have!r}" in str(error.value)
    assert f"{field}={wanted!r}" in str(error.value)


def test_load_with_matching_expectations_succeeds(reference_dir):
    expect = {"env": "tworoom", "image_size": IMAGE_SIZE, "frame_skip": FRAME_SKIP}
    assert load_dataset(reference_dir, expect=expect).meta.num_episodes == EPISODES


def test_load_with_an_unknown_expect_field_raises(reference_dir):
    with pytest.raises(DatasetError, match="'seed'.*checkable"):
        load_dataset(reference_dir, expect={"seed": 7})


def test_load_of_another_format_version_raises(tmp_path, reference_dir):
    payload = json.loads((reference_dir / META_FILE).read_text())
    payload["format_version"] += 1
    (tmp_path / META_FILE).write_text(json.dumps(payload))
    with pytest.raises(DatasetError, match="format_version"):
        load_dataset(tmp_path)


def test_load_of_a_folder_without_meta_points_to_the_collect_command(tmp_path):
    with pytest.raises(DatasetError) as error:
        load_dataset(tmp_path)
    assert META_FILE in str(error.value)
    assert "recipes/collect.py" in str(error.value)


def test_load_with_episodes_shorter_than_needed_raises(reference_dir):
    assert load_dataset(reference_dir, min_episode_steps=EPISODE_STEPS).meta.complete
    with pytest.raises(DatasetError, match=f"{EPISODE_STEPS} model steps"):
        load_dataset(reference_dir, min_episode_steps=EPISODE_STEPS + 1)


@pytest.mark.parametrize(
    ("field", "value"),
    [
        ("frame_skip", 3),
        ("seed", 8),
        ("episodes", EPISODES + 2),
        ("image_size", 32),
        ("episode_steps", EPISODE_STEPS + 1),
        ("policy", "random"),
    ],
)
def test_resume_with_other_settings_names_the_field(tmp_path, reference_dir, field, value):
    path = tmp_path / "copy"
    shutil.copytree(reference_dir, path)
    with pytest.raises(DatasetError) as error:
        collect_dataset(path, **{**COLLECT, field: value})
    assert f"{field}={value!r}" in str(error.value)
    assert_same_rows(load_dataset(path), load_dataset(reference_dir))


def test_unknown_collection_policy_lists_the_valid_ones(tmp_path):
    with pytest.raises(DatasetError, match=r"'greedy'.*\['expert', 'expert_contacts', 'random'\]"):
        collect_dataset(tmp_path / "data", **{**COLLECT, "policy": "greedy"})
    assert not (tmp_path / "data").exists()


@pytest.mark.parametrize("episodes", [0, -2])
def test_non_positive_episodes_raises(tmp_path, episodes):
    with pytest.raises(DatasetError, match="episodes must be a positive integer"):
        collect_dataset(tmp_path / "data", **{**COLLECT, "episodes": episodes})
    assert not (tmp_path / "data").exists()


# ------------------------------------------------------------------- windows and split


def test_window_buffer_samples_consecutive_steps_of_the_given_episodes(reference):
    torch.manual_seed(0)
    ids = torch.tensor([0, 2, 3])
    buffer = make_window_buffer(reference.rows_of(ids), window=4, batch_size=8)
    seen = set()
    for _ in range(5):
        batch = buffer.sample()
        assert batch.batch_size == torch.Size([8, 4])
        for window in batch.unbind(0):
            episode = int(window["episode"][0])
            assert torch.equal(window["episode"], torch.full((4,), episode))
            assert torch.equal(window["step"].diff(), torch.ones(3, dtype=torch.int64))
            rows = reference.episode(episode)[window["step"]]
            assert torch.equal(window["pixels"], rows["pixels"])
            assert torch.equal(window["action"], rows["action"])
            seen.add(episode)
    assert seen == {0, 2, 3}


@pytest.mark.parametrize(("fraction", "num_held"), [(0.0, 0), (0.25, 1), (0.35, 2)])
def test_split_is_a_disjoint_cover_with_a_rounded_holdout(reference, fraction, num_held):
    train, held = reference.split(fraction)
    assert len(held) == num_held
    assert set(train.tolist()).isdisjoint(held.tolist())
    assert sorted(train.tolist() + held.tolist()) == list(range(EPISODES))


@pytest.mark.parametrize("fraction", [-0.1, 1.0, 0.95])
def test_split_with_a_bad_fraction_raises(reference, fraction):
    with pytest.raises(DatasetError, match="holdout_fraction"):
        reference.split(fraction)


# --------------------------------------------------------------------------------- CLI


def test_collect_cli_writes_a_loadable_dataset_and_a_rerun_keeps_it(tmp_path, capsys):
    argv = [
        "env=tworoom",
        "episodes=2",
        "episode_steps=4",
        "image_size=16",
        f"out={tmp_path}",
        "progress=false",
        "hydra/job_logging=none",  # in-process: leave the test's logging handlers alone
        "hydra/hydra_logging=none",
    ]
    collect.main(argv)
    assert "2 episodes, 8 model steps" in capsys.readouterr().out
    dataset = load_dataset(tmp_path, expect={"env": "tworoom", "image_size": 16})
    assert dataset.steps.batch_size == torch.Size([8])
    assert dataset.steps["pixels"].shape[1:] == (3, 16, 16)
    before = dataset.steps.clone()

    collect.main(argv)
    after = load_dataset(tmp_path).steps
    assert all(torch.equal(before[key], after[key]) for key in ROW_KEYS)


# ------------------------------------------------------------------ the wandering expert


def test_wandering_expert_moves_much_more_than_a_random_policy(tmp_path):
    def mean_displacement_over_5_model_steps(policy):
        settings = {**COLLECT, "episodes": 4, "episode_steps": 10, "policy": policy}
        collect_dataset(tmp_path / policy, **settings)
        state = load_dataset(tmp_path / policy).steps["state"].reshape(4, 10, 2)
        return (state[:, 5:] - state[:, :5]).norm(dim=-1).mean().item()

    expert = mean_displacement_over_5_model_steps("expert")
    random = mean_displacement_over_5_model_steps("random")
    assert expert > 1.5 * random


def wall_contact_share(policy_name: str, episodes: int = 40, steps: int = 100) -> float:
    """Share of env steps whose action would carry the agent into the wall from a room."""
    _, make_policy = get_policy("tworoom", policy_name)
    env, rng, contacts = TwoRoomEnv(image_size=IMAGE_SIZE), np.random.default_rng(0), 0
    geometry = env.geometry
    for _ in range(episodes):
        env.reset(seed=int(rng.integers(2**31)))
        policy = make_policy()
        for _ in range(steps):
            state = env.get_state().copy()
            action = policy(env, rng)
            free = np.clip(state + action * env.max_speed, 0.0, 1.0)
            contacts += geometry.side(state) != 0 and geometry.crosses_wall(state, free)
            env.step(action)
    return contacts / (episodes * steps)


def test_expert_with_straight_legs_presses_into_the_wall_far_more_often():
    plain, contacts = wall_contact_share("expert"), wall_contact_share("expert_contacts")
    assert contacts > 0.03
    assert contacts > 10 * plain


@pytest.mark.parametrize(
    ("field", "value"), [("straight_prob", 1.5), ("straight_prob", -0.1), ("straight_steps", 0)]
)
def test_wandering_expert_rejects_bad_straight_legs(field, value):
    with pytest.raises(ValueError, match=field):
        TwoRoomWanderingExpert(**{field: value})


def test_default_dataset_dir_names_an_explicit_policy():
    default = default_dataset_dir("tworoom", 64, 5, 800, 0)
    named = default_dataset_dir("tworoom", 64, 5, 800, 0, "expert_contacts")
    assert default.name == "tworoom-64px-fs5-n800-s0"
    assert named.name == "tworoom-64px-fs5-n800-s0-expert_contacts"


# ------------------------------------------------------------------------- known bugs


def test_every_stored_state_is_a_valid_reset_state(tmp_path):
    settings = {**COLLECT, "episodes": 8, "episode_steps": 10, "seed": 3, "policy": "random"}
    collect_dataset(tmp_path / "data", **settings)
    env = TwoRoomEnv(image_size=IMAGE_SIZE)
    for state in load_dataset(tmp_path / "data").steps["state"].numpy():
        env.reset(options={"state": state})
