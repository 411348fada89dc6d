"""Fault injection on dataset folders (tcwm_rl.data.offline, .storage, tcwm-collect verify):
truncated, grown and garbled storage files, bad meta.json, missing storage, datasets from
before checksums, and kill -9 of a collection at random points. Every refused load, resume or
verify names the file or field and leaves every file of the folder byte-identical."""

import hashlib
import json
import os
import random
import shutil
import subprocess
import sys
import time
import warnings

import pytest
import torch
from tensordict import TensorDict

from tcwm_rl.data import collect_dataset
from tcwm_rl.data.offline import (
    META_FILE,
    STEPS_DIR,
    DatasetError,
    DatasetMeta,
    DatasetWriter,
    load_dataset,
    read_meta,
    verify_dataset,
)
from tcwm_rl.data.storage import storage_layout
from tcwm_rl.recipes import collect

IMAGE_SIZE, EPISODES, EPISODE_STEPS = 16, 4, 5
COLLECT = dict(
    env="tworoom",
    episodes=EPISODES,
    episode_steps=EPISODE_STEPS,
    frame_skip=5,
    image_size=IMAGE_SIZE,
    seed=3,
    progress=False,
)
CAPACITY = EPISODES * EPISODE_STEPS
PIXELS = f"{STEPS_DIR}/pixels.memmap"
PIXELS_BYTES = CAPACITY * 3 * IMAGE_SIZE * IMAGE_SIZE


@pytest.fixture(scope="module")
def reference_dir(tmp_path_factory):
    """A complete dataset collected in one run (do not modify: tests copy it)."""
    path = tmp_path_factory.mktemp("integrity") / "data"
    collect_dataset(path, **COLLECT)
    return path


@pytest.fixture
def folder(tmp_path, reference_dir):
    """A copy of the reference dataset to damage."""
    path = tmp_path / "data"
    shutil.copytree(reference_dir, path)
    return path


def snapshot(path):
    """Every file under ``path``: relative name -> (size, sha1)."""
    return {
        str(p.relative_to(path)): (p.stat().st_size, hashlib.sha1(p.read_bytes()).hexdigest())
        for p in sorted(path.rglob("*"))
        if p.is_file()
    }


def cli_verify(path, capsys):
    """``tcwm-collect verify path``: (exit status, stdout, stderr)."""
    with pytest.raises(SystemExit) as exit_info:
        collect.main(["verify", str(path)])
    out, err = capsys.readouterr()
    return exit_info.value.code, out, err


def edit_meta(path, change):
    payload = json.loads((path / META_FILE).read_text())
    change(payload)
    (path / META_FILE).write_text(json.dumps(payload))


def load(path):
    return load_dataset(path)


def resume(path):
    return collect_dataset(path, **COLLECT)  # a complete folder: the writer reopens it


def verify(path):
    return verify_dataset(path)


OPENERS = [load, resume, verify]


def assert_refused(path, opener, *fragments):
    """``opener(path)`` raises a DatasetError holding every fragment and writes nothing."""
    before = snapshot(path)
    with pytest.raises(DatasetError) as error:
        opener(path)
    for fragment in fragments:
        assert fragment in str(error.value), (fragment, str(error.value))
    assert snapshot(path) == before
    return str(error.value)


# ------------------------------------------------------------------- storage file sizes


@pytest.mark.parametrize("opener", OPENERS, ids=lambda f: f.__name__)
def test_a_truncated_storage_file_is_refused_with_both_sizes_and_never_grown_back(folder, opener):
    os.truncate(folder / PIXELS, 100)
    assert_refused(folder, opener, PIXELS, "is 100 bytes", f"expected {PIXELS_BYTES}")
    assert (folder / PIXELS).stat().st_size == 100


def test_a_grown_storage_file_is_refused(folder):
    with (folder / STEPS_DIR / "action.memmap").open("ab") as f:
        f.write(b"\0" * 8)
    assert_refused(folder, load, f"{STEPS_DIR}/action.memmap", "expected")


def test_every_mismatching_file_is_named_at_once(folder):
    os.truncate(folder / PIXELS, 0)
    os.truncate(folder / STEPS_DIR / "state.memmap", 4)
    message = assert_refused(folder, load, PIXELS, "is 0 bytes", "state.memmap", "is 4 bytes")
    assert "proprio" not in message


def test_a_row_count_other_than_the_capacity_is_refused(folder):
    edit_meta(folder, lambda m: m.update(capacity=CAPACITY + 1))
    assert_refused(folder, load, PIXELS, f"holds {CAPACITY} rows", f"capacity is {CAPACITY + 1}")


@pytest.mark.parametrize("opener", OPENERS, ids=lambda f: f.__name__)
def test_a_missing_storage_file_is_named(folder, opener):
    (folder / STEPS_DIR / "proprio.memmap").unlink()
    assert_refused(folder, opener, str(folder), f"{STEPS_DIR}/proprio.memmap is missing")


@pytest.mark.parametrize("opener", OPENERS, ids=lambda f: f.__name__)
def test_meta_json_without_storage_names_the_folder(folder, opener):
    shutil.rmtree(folder / STEPS_DIR)
    assert_refused(folder, opener, str(folder), f"storage {STEPS_DIR}/ is missing")


@pytest.mark.parametrize(
    ("damage", "fragment"),
    [(lambda p: p.write_text('{"pixels": {"dty'), "not valid JSON"), (os.remove, "is missing")],
    ids=["truncated", "missing"],
)
def test_a_damaged_storage_layout_file_is_named(folder, damage, fragment):
    damage(folder / STEPS_DIR / "meta.json")
    assert_refused(folder, load, f"{STEPS_DIR}/meta.json", fragment)


# --------------------------------------------------------------------------- meta.json

BAD_META = {
    "truncated": (lambda p: p.write_text(p.read_text()[:40]), ["not valid JSON"]),
    "garbage": (lambda p: p.write_bytes(b"\xff\xfe{"), ["not valid JSON"]),
    "not an object": (lambda p: p.write_text("[1, 2]"), ["holds a JSON list, not an object"]),
    "field missing": (
        lambda p: edit_meta(p.parent, lambda m: m.pop("capacity")),
        ["lacks the field 'capacity'"],
    ),
    "wrong type": (
        lambda p: edit_meta(p.parent, lambda m: m.update(num_steps="abc")),
        ["field 'num_steps' is 'abc' (str), expected int"],
    ),
    "float count": (
        lambda p: edit_meta(p.parent, lambda m: m.update(num_episodes=1.5)),
        ["field 'num_episodes' is 1.5 (float), expected int"],
    ),
    "bool count": (
        lambda p: edit_meta(p.parent, lambda m: m.update(capacity=True)),
        ["field 'capacity' is True (bool), expected int"],
    ),
    "unknown field": (
        lambda p: edit_meta(p.parent, lambda m: m.update(colour="red")),
        ["unknown field(s) ['colour']"],
    ),
    "bad checksums": (
        lambda p: edit_meta(p.parent, lambda m: m.update(checksums={PIXELS: 7})),
        ["field 'checksums'", "expected dict[str, str] | None"],
    ),
    "negative count": (
        lambda p: edit_meta(p.parent, lambda m: m.update(num_steps=-1)),
        ["field 'num_steps' is -1, expected >= 0"],
    ),
    "more steps than capacity": (
        lambda p: edit_meta(p.parent, lambda m: m.update(num_steps=CAPACITY + 1)),
        [f"num_steps={CAPACITY + 1} exceeds capacity={CAPACITY}"],
    ),
}


@pytest.mark.parametrize("opener", OPENERS, ids=lambda f: f.__name__)
@pytest.mark.parametrize("case", list(BAD_META))
def test_a_bad_meta_json_names_the_folder_and_the_field(folder, opener, case):
    damage, fragments = BAD_META[case]
    damage(folder / META_FILE)
    assert_refused(folder, opener, str(folder), *fragments)


# ------------------------------------------------------------------ contents, checksums


def garble(path, offset, size=16, seed=0):
    """Overwrite ``size`` bytes at ``offset`` with random bytes that differ from the old ones."""
    rng = random.Random(seed)
    with path.open("r+b") as f:
        f.seek(offset)
        old = f.read(size)
        new = bytes((b + rng.randint(1, 255)) % 256 for b in old)
        f.seek(offset)
        f.write(new)


def test_garbled_rows_load_by_size_but_not_with_checksums(folder, capsys):
    garble(folder / PIXELS, PIXELS_BYTES // 2)
    before = snapshot(folder)
    assert load_dataset(folder).meta.num_episodes == EPISODES  # sizes alone cannot tell
    message = assert_refused(
        folder, lambda p: load_dataset(p, verify_checksums=True), PIXELS, "checksum mismatch"
    )
    assert "action.memmap" not in message  # only the garbled file is named
    status, _, err = cli_verify(folder, capsys)
    assert status == 1 and PIXELS in err and "checksum mismatch" in err
    assert snapshot(folder) == before


def test_a_garbled_episode_column_is_refused_at_every_load(folder, capsys):
    garble(folder / STEPS_DIR / "episode.memmap", 8 * (EPISODE_STEPS + 1), size=8)
    assert_refused(folder, load, f"{STEPS_DIR}/episode.memmap holds", f"counts {EPISODES}")
    status, _, err = cli_verify(folder, capsys)
    assert status == 1
    assert f"{STEPS_DIR}/episode.memmap: checksum mismatch" in err
    assert "cannot be checked" in err


@pytest.mark.parametrize("killed_at", [0, EPISODES - 1])
def test_a_kill_mid_episode_leaves_rows_past_the_finished_ones_that_do_not_matter(
    tmp_path, monkeypatch, reference_dir, killed_at
):
    path, original_append = tmp_path / "killed", DatasetWriter.append

    def append_half_of_the_last_then_die(writer, episode):
        if writer.meta.num_episodes == killed_at:
            start = writer.meta.num_steps
            writer.steps[start : start + 2] = episode[:2]
            raise KeyboardInterrupt  # stands in for the kill
        original_append(writer, episode)

    with monkeypatch.context() as patch:
        patch.setattr(DatasetWriter, "append", append_half_of_the_last_then_die)
        with pytest.raises(KeyboardInterrupt):
            collect_dataset(path, **COLLECT)
    garble(path / PIXELS, PIXELS_BYTES - 100)  # rows of no finished episode
    assert f"OK for 6 files, {killed_at} of {EPISODES} episodes" in verify_dataset(path)
    collect_dataset(path, **COLLECT)
    assert read_meta(path) == read_meta(reference_dir)  # same counts and checksums
    assert "checksums OK" in verify_dataset(path)


def test_episodes_of_different_lengths_verify_and_a_changed_one_is_named(tmp_path):
    meta = DatasetMeta(
        env="tworoom", image_size=1, frame_skip=1, action_dim=1, action_low=-1.0,
        action_high=1.0, episode_steps=2, policy="test", seed=0, target_episodes=3, capacity=10,
    )  # fmt: skip
    row = TensorDict({"episode": torch.tensor(0), "value": torch.zeros(2)}, batch_size=[])
    writer = DatasetWriter.create(tmp_path / "uneven", meta, row)
    for index, length in enumerate([3, 5, 2]):
        rows = {"episode": torch.full((length,), index), "value": torch.rand(length, 2)}
        writer.append(TensorDict(rows, batch_size=[length]))
    assert load_dataset(tmp_path / "uneven").episode_lengths.tolist() == [3, 5, 2]
    assert "OK for 2 files, 3 of 3 episodes (10 rows)" in verify_dataset(tmp_path / "uneven")
    garble(tmp_path / "uneven" / STEPS_DIR / "value.memmap", 4 * 8, size=4)  # row 4: episode 1
    assert_refused(tmp_path / "uneven", verify, f"{STEPS_DIR}/value.memmap: checksum mismatch")
    assert meta.checksums is None  # the caller's meta is left as it was


def test_checksums_are_the_documented_chain_over_episodes(reference_dir):
    meta = read_meta(reference_dir)
    steps = TensorDict.load_memmap(reference_dir / STEPS_DIR, mode="r")
    names = {f.name: f.key for f in storage_layout(reference_dir)}
    assert set(meta.checksums) == set(names) and PIXELS in names
    for name, key in names.items():
        digest = ""
        for e in range(EPISODES):
            rows = steps.get(key)[e * EPISODE_STEPS : (e + 1) * EPISODE_STEPS]
            chained = hashlib.sha1(bytes.fromhex(digest))
            chained.update(rows.contiguous().view(torch.uint8).numpy())
            digest = chained.hexdigest()
        assert meta.checksums[name] == digest, name


def test_verify_command_reports_a_good_dataset(reference_dir, capsys):
    status, out, _ = cli_verify(reference_dir, capsys)
    assert status == 0
    assert f"checksums OK for {len(read_meta(reference_dir).checksums)} files" in out
    assert f"{EPISODES} of {EPISODES} episodes" in out


def test_verify_command_without_a_folder_prints_its_usage(capsys):
    with pytest.raises(SystemExit) as exit_info:
        collect.main(["verify"])
    assert exit_info.value.code == 2
    assert "usage: tcwm-collect verify DIR" in capsys.readouterr().err


# ---------------------------------------------------------------- datasets before checksums


def without_checksums(path):
    edit_meta(path, lambda m: m.pop("checksums"))


def test_a_dataset_from_before_checksums_loads_and_verifies_as_no_checksums(folder, capsys):
    without_checksums(folder)
    before = snapshot(folder)
    assert load_dataset(folder).meta.checksums is None
    with pytest.warns(UserWarning, match="no checksums"):
        load_dataset(folder, verify_checksums=True)
    status, out, _ = cli_verify(folder, capsys)
    assert status == 0 and "no checksums" in out
    assert snapshot(folder) == before


def test_a_dataset_from_before_checksums_resumes_without_them(tmp_path, reference_dir):
    path = tmp_path / "old"
    collect_dataset(path, **{**COLLECT, "episodes": EPISODES})
    edit_meta(path, lambda m: m.update(num_episodes=2, num_steps=2 * EPISODE_STEPS))
    without_checksums(path)
    meta = collect_dataset(path, **COLLECT)
    assert meta.complete and meta.checksums is None
    reference = load_dataset(reference_dir)
    assert torch.equal(load_dataset(path).steps["pixels"], reference.steps["pixels"])


# ----------------------------------------------------------------------- loads never write


def test_writes_into_loaded_rows_never_reach_the_files(folder):
    before = snapshot(folder)
    dataset = load_dataset(folder, verify_checksums=True)
    dataset.steps["pixels"][0] = 255
    dataset.steps["action"][:] = 0.0
    del dataset
    assert snapshot(folder) == before
    assert "checksums OK" in verify_dataset(folder)


def test_a_resumed_writer_refuses_a_truncated_file_before_writing(folder):
    os.truncate(folder / PIXELS, PIXELS_BYTES // 2)
    assert_refused(folder, DatasetWriter.resume, PIXELS, f"expected {PIXELS_BYTES}")


# ---------------------------------------------------------------------- kill -9 collection

KILL_EPISODES, KILL_STEPS, KILLS = 120, 6, 3
KILL_COLLECT = {**COLLECT, "episodes": KILL_EPISODES, "episode_steps": KILL_STEPS, "seed": 11}


def episodes_on_disk(path):
    try:
        return json.loads((path / META_FILE).read_text())["num_episodes"]
    except (FileNotFoundError, json.JSONDecodeError, KeyError):
        return -1


@pytest.mark.slow
def test_kill_9_at_random_points_loses_at_most_the_episode_in_flight(tmp_path):
    """SIGKILL a tcwm-collect process a few times at seeded random points (after a random
    number of episodes, plus a random part of the next one), resume it, and compare with an
    uninterrupted collection."""
    reference_path = tmp_path / "reference"
    collect_dataset(reference_path, **KILL_COLLECT)
    reference = load_dataset(reference_path)
    out = tmp_path / "killed"
    command = [sys.executable, "-m", "tcwm_rl.recipes.collect"]
    command += [f"{k}={v}" for k, v in KILL_COLLECT.items() if k != "progress"]
    command += ["progress=false", f"out={out}"]
    rng = random.Random(24)
    for threshold in sorted(rng.sample(range(1, KILL_EPISODES - 10), KILLS)):
        process = subprocess.Popen(command, cwd=tmp_path, stdout=subprocess.DEVNULL)
        deadline = time.monotonic() + 300
        while (seen := episodes_on_disk(out)) < threshold:
            assert process.poll() is None, "the collection ended before its kill point"
            assert time.monotonic() < deadline, "no progress"
            time.sleep(0.002)
        time.sleep(rng.uniform(0.0, 0.03))  # into the next episode, or its meta.json write
        process.kill()
        process.wait()
        meta = read_meta(out)
        assert seen <= meta.num_episodes < KILL_EPISODES
        assert "checksums OK" in verify_dataset(out)  # every finished episode intact
        rows = TensorDict.load_memmap(out / STEPS_DIR, mode="r")[: meta.num_steps]
        for key in reference.steps.keys(include_nested=True):
            assert torch.equal(rows[key], reference.steps[key][: meta.num_steps]), key
    subprocess.run(command, cwd=tmp_path, check=True, stdout=subprocess.DEVNULL, timeout=300)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # it has checksums, all of them match
        resumed = load_dataset(out, verify_checksums=True)
    assert resumed.meta == reference.meta
    for key in reference.steps.keys(include_nested=True):
        assert torch.equal(resumed.steps[key], reference.steps[key]), key
