"""Import of stable-worldmodel HDF5 datasets (tcwm_rl.data.hdf5_import, tcwm-collect
import_hdf5=...): the rows are the reference reader's clips, the import resumes after a
kill without duplicating an episode, every bad input names the file and what was expected,
and the folder trains a LeWM batch."""

import importlib
import importlib.util
import os
import sys
import types
from pathlib import Path

import numpy as np
import pytest
import torch
import torch.nn.functional as F

h5py = pytest.importorskip("h5py")

from tcwm_rl.data import hdf5_import as importer  # noqa: E402
from tcwm_rl.data.hdf5_import import episode_plan, import_hdf5  # noqa: E402
from tcwm_rl.data.offline import (  # noqa: E402
    DatasetError,
    DatasetWriter,
    load_dataset,
    make_window_buffer,
    read_meta,
)
from tcwm_rl.recipes import collect  # noqa: E402
from tcwm_rl.recipes.config import compose_config  # noqa: E402

FRAME_SKIP = 3
IMAGE_SIZE = 16
LENGTHS = [13, 7, 2, 11]  # env steps; episode 2 is shorter than a block
COLUMNS = ("pixels", "action", "proprio", "state")
IMPORT = dict(env="tworoom", frame_skip=FRAME_SKIP, image_size=IMAGE_SIZE, progress=False)


class SimulatedKill(Exception):
    """Stands in for the process being killed mid-import."""


def make_episodes(lengths=LENGTHS, size=IMAGE_SIZE, seed=0) -> list[dict[str, np.ndarray]]:
    """Episodes as ``World.collect`` records them: row t holds the observation at env step t
    and the action taken from it; the last row's action is NaN (the reset's, rotated)."""
    rng = np.random.default_rng(seed)
    episodes = []
    for length in lengths:
        action = rng.uniform(-1, 1, (length, 2)).astype(np.float32)
        action[-1] = np.nan
        episodes.append(
            {
                "pixels": rng.integers(0, 256, (length, size, size, 3), dtype=np.uint8),
                "action": action,
                "proprio": rng.normal(size=(length, 2)).astype(np.float32),
                "state": rng.normal(size=(length, 4)).astype(np.float32),
            }
        )
    return episodes


def write_h5(path: Path, episodes, drop=(), columns=None) -> Path:
    """The stable-worldmodel layout written with plain h5py; ``drop`` leaves datasets out,
    ``columns`` replaces columns by arrays."""
    lengths = np.array([len(e["action"]) for e in episodes], np.int32)
    data = {
        "ep_len": lengths,
        "ep_offset": np.concatenate([[0], np.cumsum(lengths)[:-1]]).astype(np.int64),
        **{name: np.concatenate([e[name] for e in episodes]) for name in COLUMNS},
        **(columns or {}),
    }
    with h5py.File(path, "w") as f:
        for name, array in data.items():
            if name not in drop:
                f.create_dataset(name, data=array)
    return path


@pytest.fixture
def episodes():
    return make_episodes()


@pytest.fixture
def h5_file(tmp_path, episodes):
    return write_h5(tmp_path / "data.h5", episodes)


@pytest.fixture
def imported(tmp_path, h5_file):
    """(folder, meta) of ``h5_file`` imported in one run."""
    out = tmp_path / "one_run"
    return out, import_hdf5(h5_file, out, **IMPORT)


@pytest.fixture(scope="module")
def reference_hdf5():
    """stable-worldmodel 0.1.1's ``data/formats/hdf5.py`` module (``HDF5Dataset``,
    ``HDF5Writer``), loaded from its files without the package's ``__init__`` (which imports
    its whole dependency set); skips when the reference is not installed. hdf5plugin, which
    that module imports only to register compression filters, is stubbed when absent (these
    files are not compressed)."""
    spec = importlib.util.find_spec("stable_worldmodel")
    if spec is None or not spec.submodule_search_locations:
        pytest.skip("stable-worldmodel 0.1.1 is not installed (pip install --no-deps ...)")
    root = Path(next(iter(spec.submodule_search_locations)))

    def package(name: str, folder: Path) -> types.ModuleType:
        module = types.ModuleType(name)
        module.__path__ = [str(folder)]
        return module

    utils = types.ModuleType("stable_worldmodel.data.utils")
    utils.get_cache_dir = lambda *args, **kwargs: None  # only for datasets opened by name
    stubs = {
        "stable_worldmodel": package("stable_worldmodel", root),
        "stable_worldmodel.data": package("stable_worldmodel.data", root / "data"),
        "stable_worldmodel.data.formats": package(
            "stable_worldmodel.data.formats", root / "data" / "formats"
        ),
        "stable_worldmodel.data.utils": utils,
    }
    if importlib.util.find_spec("hdf5plugin") is None:
        stubs["hdf5plugin"] = types.ModuleType("hdf5plugin")
    saved = {k: v for k, v in sys.modules.items() if k.startswith("stable_worldmodel")}
    sys.modules.update(stubs)
    try:
        return importlib.import_module("stable_worldmodel.data.formats.hdf5")
    finally:
        for key in [k for k in sys.modules if k.startswith("stable_worldmodel")]:
            del sys.modules[key]
        if "hdf5plugin" in stubs:
            del sys.modules["hdf5plugin"]
        sys.modules.update(saved)


def plan_ids(lengths=LENGTHS, **kwargs) -> dict[tuple[int, int], int]:
    """(source episode, phase) -> episode id in the imported folder."""
    plan = episode_plan(np.array(lengths), FRAME_SKIP, **kwargs)
    return {(p.source, p.phase): i for i, p in enumerate(plan)}


def assert_same_folder(path, other):
    a, b = load_dataset(path), load_dataset(other)
    assert a.meta == b.meta
    keys = set(a.steps.keys())
    assert keys == set(b.steps.keys())
    for key in keys:
        assert torch.equal(a.steps[key], b.steps[key]), key


# ------------------------------------------------------------------------------ mapping


def test_rows_are_block_starts_and_concatenated_action_blocks(imported, episodes):
    path, meta = imported
    dataset = load_dataset(path)
    ids = plan_ids()
    column = np.concatenate([e["action"] for e in episodes]).astype(np.float64)
    column = column[~np.isnan(column).any(axis=1)]
    mean = column.mean(axis=0)
    # Phase p of an episode of L env steps has (L - p) // 3 rows; episode 2 (2 steps) none.
    expected_order = [(source, phase) for source in (0, 1, 3) for phase in range(FRAME_SKIP)]
    assert list(ids) == expected_order
    assert dataset.episode_lengths.tolist() == [4, 4, 3, 2, 2, 1, 3, 3, 3]
    assert (meta.episode_steps, meta.num_steps, meta.action_dim) == (1, 25, 2)
    for (source, phase), index in ids.items():
        rows, ep = dataset.episode(index), episodes[source]
        n = len(rows)
        starts = phase + FRAME_SKIP * np.arange(n)
        np.testing.assert_array_equal(
            rows["pixels"].numpy(), ep["pixels"][starts].transpose(0, 3, 1, 2)
        )
        np.testing.assert_array_equal(rows["state"].numpy(), ep["state"][starts])
        np.testing.assert_array_equal(rows["proprio"].numpy(), ep["proprio"][starts])
        actions = ep["action"][phase : phase + n * FRAME_SKIP]
        blocks = np.where(np.isnan(actions), mean.astype(np.float32), actions).reshape(n, -1)
        np.testing.assert_array_equal(rows["action"].numpy(), blocks)
        assert rows["episode"].tolist() == [index] * n and rows["step"].tolist() == list(range(n))
    # A block holds the NaN last action when the phase's blocks end exactly at the end:
    # episodes 0 (13 = 1 + 4 x 3), 1 (7 = 1 + 2 x 3) and 3 (11 = 2 + 3 x 3), 2 entries each.
    assert meta.extra["filled_nan_actions"] == 6
    assert not dataset.steps["action"].isnan().any()
    # the reference's action statistics: the whole column (every episode, the one too short
    # for a block too), NaN rows left out, population std; a NaN action is written as the
    # mean, the reference's z-scored fill of 0
    stats = meta.extra["import"]["action_stats"]
    np.testing.assert_allclose(stats["mean"], mean, rtol=1e-12)
    np.testing.assert_allclose(stats["std"], column.std(axis=0), rtol=1e-12)


def test_aligned_blocks_only_keep_phase_zero(tmp_path, h5_file, episodes):
    meta = import_hdf5(h5_file, tmp_path / "aligned", every_phase=False, **IMPORT)
    dataset = load_dataset(tmp_path / "aligned")
    assert dataset.episode_lengths.tolist() == [4, 2, 3]
    assert meta.extra["import"]["every_phase"] is False
    np.testing.assert_array_equal(
        dataset.episode(2)["pixels"].numpy(), episodes[3]["pixels"][[0, 3, 6]].transpose(0, 3, 1, 2)
    )


def test_min_episode_steps_drops_short_phases(tmp_path, h5_file):
    meta = import_hdf5(h5_file, tmp_path / "long", min_episode_steps=3, **IMPORT)
    assert meta.episode_steps == 3
    assert load_dataset(tmp_path / "long").episode_lengths.tolist() == [4, 4, 3, 3, 3, 3]


def test_rows_equal_the_reference_readers_clips(tmp_path, reference_hdf5):
    """Files written by the reference's HDF5Writer; every clip its HDF5Dataset reads
    (frameskip 3, 3 model steps: clips start at every env step) is one window of the
    import, and the import has no other window."""
    lengths, num_steps = [13, 7, 2, 11, 9], 3
    path = tmp_path / "reference.h5"
    with reference_hdf5.HDF5Writer(path) as writer:
        for episode in make_episodes(lengths, seed=3):
            writer.write_episode({k: list(v) for k, v in episode.items()})
    reader = reference_hdf5.HDF5Dataset(
        path=path, frameskip=FRAME_SKIP, num_steps=num_steps, keys_to_load=list(COLUMNS)
    )
    meta = import_hdf5(path, tmp_path / "out", **IMPORT)
    dataset = load_dataset(tmp_path / "out")
    ids = plan_ids(lengths)
    fill = torch.tensor(meta.extra["import"]["action_stats"]["mean"], dtype=torch.float32)
    windows = sum(max(int(n) - num_steps + 1, 0) for n in dataset.episode_lengths)
    assert windows == len(reader) > 0
    for index in range(len(reader)):
        clip = reader[index]
        source, start = reader.clip_indices[index]
        episode = ids[(source, start % FRAME_SKIP)]
        first = start // FRAME_SKIP
        ours = dataset.episode(episode)[first : first + num_steps]
        assert torch.equal(ours["pixels"], clip["pixels"])
        # the reference's NaN action, z-scored then set to 0, is the mean action
        actions = clip["action"].view(num_steps, FRAME_SKIP, -1)
        filled = torch.where(actions.isnan(), fill, actions).view(num_steps, -1)
        assert torch.equal(ours["action"], filled)
        for key in ("proprio", "state"):
            assert torch.equal(ours[key], clip[key]), key


def test_resize_option_interpolates_to_the_image_size(tmp_path):
    episodes = make_episodes([8], size=32)
    path = write_h5(tmp_path / "big.h5", episodes)
    with pytest.raises(DatasetError, match=r"'pixels' holds 32x32 frames.*image_size=16"):
        import_hdf5(path, tmp_path / "refused", **IMPORT)
    assert not (tmp_path / "refused").exists()
    import_hdf5(path, tmp_path / "small", resize=True, **IMPORT)
    frames = torch.from_numpy(episodes[0]["pixels"][[0, 3]]).permute(0, 3, 1, 2)
    expected = F.interpolate(frames.float(), size=(16, 16), mode="bilinear", antialias=True)
    got = load_dataset(tmp_path / "small").episode(0)["pixels"]
    assert got.shape == (2, 3, 16, 16) and got.dtype == torch.uint8
    assert (got.float() - expected).abs().max() <= 0.5


# ------------------------------------------------------------------------------ resume


def _kill_before_episode(monkeypatch, number: int, half: bool = False):
    """Die when episode ``number`` is appended: before any of its rows reach disk, or (with
    ``half``) after half of them did."""
    original = DatasetWriter.append

    def append(writer, rows):
        if writer.meta.num_episodes == number:
            if half:
                start = writer.meta.num_steps
                writer.steps[start : start + len(rows) // 2 + 1] = rows[: len(rows) // 2 + 1]
            raise SimulatedKill
        original(writer, rows)

    monkeypatch.setattr(DatasetWriter, "append", append)


@pytest.mark.parametrize("half", [False, True])
def test_a_killed_import_loads_as_incomplete_and_resumes_to_the_one_run_folder(
    tmp_path, monkeypatch, h5_file, imported, half
):
    out = tmp_path / "killed"
    with monkeypatch.context() as patch:
        _kill_before_episode(patch, 4, half)  # mid-way through source episode 1's phases
        with pytest.raises(SimulatedKill):
            import_hdf5(h5_file, out, **IMPORT)
    meta = read_meta(out)
    assert (meta.num_episodes, meta.num_steps) == (4, 4 + 4 + 3 + 2)
    with pytest.raises(DatasetError, match="incomplete"):
        load_dataset(out)
    with monkeypatch.context() as patch:
        patch.setattr(importer, "REOPEN_BYTES", 1)  # reopen the memory map after each episode
        assert import_hdf5(h5_file, out, **IMPORT).complete
    assert_same_folder(out, imported[0])
    assert import_hdf5(h5_file, out, **IMPORT) == read_meta(out)  # a complete folder: no-op


def test_a_resume_from_another_file_or_setting_is_refused(tmp_path, monkeypatch, h5_file):
    out = tmp_path / "partial"
    with monkeypatch.context() as patch:
        _kill_before_episode(patch, 2)
        with pytest.raises(SimulatedKill):
            import_hdf5(h5_file, out, **IMPORT)
    other = write_h5(tmp_path / "other.h5", make_episodes(seed=1))
    os.utime(other, ns=(h5_file.stat().st_atime_ns, h5_file.stat().st_mtime_ns + 10**9))
    with pytest.raises(DatasetError, match=r"extra\['source'\]"):
        import_hdf5(other, out, **IMPORT)
    with pytest.raises(DatasetError, match="frame_skip=3.*frame_skip=2"):
        import_hdf5(h5_file, out, **{**IMPORT, "frame_skip": 2})
    with pytest.raises(DatasetError, match=r"extra\['import'\]"):
        import_hdf5(h5_file, out, min_episode_steps=1, every_phase=True, resize=True, **IMPORT)
    assert read_meta(out).num_episodes == 2  # nothing was written by the refused runs


# ------------------------------------------------------------------------------ bad input


@pytest.mark.parametrize("missing", ["ep_len", "ep_offset"])
def test_a_file_without_the_episode_layout_is_refused(tmp_path, episodes, missing):
    path = write_h5(tmp_path / "bad.h5", episodes, drop=[missing])
    with pytest.raises(DatasetError, match=rf"bad\.h5 has no '{missing}' dataset.*'ep_len' and"):
        import_hdf5(path, tmp_path / "out", **IMPORT)


def test_columns_of_unequal_length_are_refused(tmp_path, episodes):
    short = np.concatenate([e["proprio"] for e in episodes])[:-2]
    path = write_h5(tmp_path / "bad.h5", episodes, columns={"proprio": short})
    with pytest.raises(
        DatasetError, match=r"bad\.h5: column 'proprio' has shape \(31, 2\).*33 rows"
    ):
        import_hdf5(path, tmp_path / "out", **IMPORT)


def test_an_episode_past_the_columns_end_is_refused(tmp_path, episodes):
    lengths = np.array(LENGTHS[:-1] + [LENGTHS[-1] + 5], np.int32)
    path = write_h5(tmp_path / "bad.h5", episodes, columns={"ep_len": lengths})
    with pytest.raises(DatasetError, match="episode 3 spans rows 22-38.*33 rows"):
        import_hdf5(path, tmp_path / "out", **IMPORT)


def test_a_truncated_file_is_refused(tmp_path, h5_file):
    size = h5_file.stat().st_size
    os.truncate(h5_file, size // 2)
    with pytest.raises(DatasetError, match=r"data\.h5 cannot be opened as an HDF5 file.*truncated"):
        import_hdf5(h5_file, tmp_path / "out", **IMPORT)
    assert not (tmp_path / "out").exists()


def test_frames_actions_and_columns_unlike_the_config_are_refused(tmp_path, episodes):
    path = write_h5(tmp_path / "data.h5", episodes)
    with pytest.raises(DatasetError, match="no episode has 1 complete block.*frame_skip=20.*2-13"):
        import_hdf5(path, tmp_path / "out", **{**IMPORT, "frame_skip": 20})
    with pytest.raises(DatasetError, match="frame_skip must be a positive integer"):
        import_hdf5(path, tmp_path / "out", **{**IMPORT, "frame_skip": 0})
    with pytest.raises(DatasetError, match=r"no 'reward' dataset.*'action', 'ep_len'"):
        import_hdf5(path, tmp_path / "out", extra_columns=["reward"], **IMPORT)
    with pytest.raises(DatasetError, match="column 'step' cannot be imported"):
        import_hdf5(path, tmp_path / "out", extra_columns=["step"], **IMPORT)
    wide = write_h5(tmp_path / "wide.h5", episodes, columns={"action": np.zeros((33, 3))})
    with pytest.raises(
        DatasetError, match="'action' has 3 entries per env step; env 'tworoom' takes 2"
    ):
        import_hdf5(wide, tmp_path / "out", **IMPORT)
    floats = np.concatenate([e["pixels"] for e in episodes]).astype(np.float32)
    bad = write_h5(tmp_path / "float.h5", episodes, columns={"pixels": floats})
    with pytest.raises(DatasetError, match=r"'pixels' has shape .* float32; expected uint8"):
        import_hdf5(bad, tmp_path / "out", **IMPORT)
    assert not (tmp_path / "out").exists()
    import_hdf5(path, tmp_path / "out", extra_columns=["proprio"], **IMPORT)
    assert set(load_dataset(tmp_path / "out").steps.keys()) == {
        "pixels",
        "action",
        "proprio",
        "episode",
        "step",
    }
    with pytest.raises(DatasetError, match="frame_skip=3.*frame_skip=5"):
        load_dataset(tmp_path / "out", expect={"frame_skip": 5})


def test_missing_h5py_names_the_extra(tmp_path, h5_file, monkeypatch):
    monkeypatch.setitem(sys.modules, "h5py", None)
    with pytest.raises(ImportError, match=r"pip install 'tcwm_rl\[hdf5\]'"):
        import_hdf5(h5_file, tmp_path / "out", **IMPORT)


# ------------------------------------------------------------------------------ use


def test_tcwm_collect_imports_and_the_folder_trains_a_lewm_batch(tmp_path, lewm_tiny):
    from tcwm_rl.objectives import JEPALoss, SIGReg
    from tcwm_rl.recipes import lewm
    from tcwm_rl.recipes.goal import build_world_model, prepare_dataset

    source = write_h5(tmp_path / "tworoom.h5", make_episodes([40, 31, 35], size=32))
    # Phases with >= 6 blocks: 40 env steps 5 (8, 7, 7, 7, 7), 31 two (6, 6), 35 five (7, 6 x 4).
    out = tmp_path / "imported"
    cfg = compose_config(
        collect.CONFIG_DIR,
        overrides=[
            f"import_hdf5={source}",
            "env=tworoom",
            "frame_skip=5",
            "image_size=32",
            "hdf5.min_episode_steps=6",
            f"out={out}",
            "progress=false",
        ],
    )
    meta = collect.run(cfg)
    assert meta.complete and meta.policy == "hdf5" and meta.num_episodes == 12

    cfg = compose_config(lewm.CONFIG_DIR, overrides=[*lewm_tiny, f"dataset.path={out}"])
    torch.manual_seed(0)
    dataset = prepare_dataset(cfg, collect=False)
    train, _ = dataset.split(cfg.dataset.holdout)
    world_model = build_world_model(cfg, dataset)
    loss = JEPALoss(world_model, sigreg=SIGReg(cfg.loss.num_projections, cfg.loss.num_knots))
    buffer = make_window_buffer(dataset.rows_of(train), cfg.model.history + 1, cfg.batch_size)
    batch = buffer.sample()
    assert batch.batch_size == (cfg.batch_size, cfg.model.history + 1)
    assert torch.all(batch["episode"] == batch["episode"][:, :1])
    losses = loss(batch)
    total = losses["loss_pred"] + losses["loss_sigreg"]
    assert torch.isfinite(total)
    total.backward()
    grads = [p.grad for p in world_model.parameters() if p.grad is not None]
    assert grads and any(g.abs().sum() > 0 for g in grads)


def test_an_imported_dataset_is_z_scored_with_the_files_statistics(imported):
    """The recipes z-score an imported dataset with the statistics of the source file's
    action column (the reference's), not a fit over our rows, which repeat each env action
    once per phase and hold the filled means."""
    from omegaconf import OmegaConf

    from tcwm_rl.recipes.goal import action_normalizer

    path, meta = imported
    dataset = load_dataset(path)
    cfg = OmegaConf.create({"dataset": {"normalize_actions": True}})
    normalizer = action_normalizer(cfg, dataset)
    stats = meta.extra["import"]["action_stats"]
    torch.testing.assert_close(normalizer.mean, torch.tensor(stats["mean"], dtype=torch.float32))
    torch.testing.assert_close(normalizer.std, torch.tensor(stats["std"], dtype=torch.float32))
    refit = normalizer.fit(dataset.steps["action"], FRAME_SKIP)
    assert not torch.allclose(refit.std, normalizer.std)  # the fit over our rows differs
