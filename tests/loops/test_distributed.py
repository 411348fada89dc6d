"""Training on several ranks (``loops/distributed.py``), 2 gloo processes on CPU: DDP updates
with SIGReg and global InfoNCE equal one process's on the concatenated batches and leave the
ranks' weights identical; the recipes train under ``torchrun``'s environment, write once, and
resume on another number of ranks; bad settings are named."""

import json
import os
import socket
from pathlib import Path

import pytest
import torch
import torch.multiprocessing as mp
from tensordict import TensorDict
from torch import nn

from tcwm_rl.data.storage import DatasetError
from tcwm_rl.loops import Updater
from tcwm_rl.loops.distributed import (
    SINGLE,
    Ranks,
    any_rank,
    rank_seed,
    shard_episodes,
    start_distributed,
    wrap_loss,
)
from tcwm_rl.loops.logging import host_scalars
from tcwm_rl.objectives import SIGReg
from tcwm_rl.objectives.tcwm import info_nce

WORLD = 2
STEPS = 3


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _join(rank: int, port: int) -> Ranks:
    """What ``torchrun`` sets for each worker, then the recipes' own start."""
    # one thread: a forked child must not use the intra-op pool its parent may have started
    torch.set_num_threads(1)
    env = {"RANK": rank, "LOCAL_RANK": rank, "WORLD_SIZE": WORLD, "MASTER_PORT": port}
    os.environ.update({k: str(v) for k, v in env.items()}, MASTER_ADDR="127.0.0.1")
    return start_distributed(torch.device("cpu"))


def _fork(worker, *args) -> None:
    # fork: the children inherit the imported modules (spawn re-imports torchrl, ~8 s here)
    mp.start_processes(worker, args=args, nprocs=WORLD, start_method="fork")


class Objective(nn.Module):
    """A linear encoder trained with next-embedding MSE + SIGReg + global InfoNCE: the terms
    whose batch statistics cross ranks, as JEPALoss's and TCWMLoss's."""

    def __init__(self) -> None:
        super().__init__()
        torch.manual_seed(0)
        self.encoder, self.target = nn.Linear(6, 8), nn.Linear(3, 8)
        self.sigreg = SIGReg(num_projections=16)

    def forward(self, td: TensorDict) -> TensorDict:
        z = self.encoder(td["x"])
        torch.manual_seed(int(td["seed"][0]))  # the same directions in both runs
        return TensorDict(
            {
                "loss_mse": (z[:, :-1] - z[:, 1:]).pow(2).mean(),
                "loss_sigreg": self.sigreg(z),
                "loss_nce": info_nce(z[:, 0], self.target(td["p"])),
            },
            [],
        )


def _batches() -> list[TensorDict]:
    """Every update's global batch of 2 x 6 rows (rank r takes rows r::2)."""
    g = torch.Generator().manual_seed(1)
    return [
        TensorDict(
            {
                "x": torch.randn(12, 2, 6, generator=g),
                "p": torch.randn(12, 3, generator=g),
                "seed": torch.full((12,), 10 + t),
            },
            [12],
        )
        for t in range(STEPS)
    ]


def _train(objective: nn.Module, forward: nn.Module, rank: int, world: int) -> list[dict]:
    optimizer = torch.optim.Adam(objective.parameters(), 1e-2)
    updater = Updater(objective, {"m": optimizer}, forward=forward)
    return [host_scalars(updater.step(b[rank::world])) for b in _batches()]


def _ddp_worker(rank: int, port: int, folder: str) -> None:
    ranks = _join(rank, port)
    objective = Objective()
    if rank == 1:  # DDP broadcasts rank 0's weights: rank 1's own init must not matter
        nn.init.zeros_(objective.encoder.weight)
    metrics = _train(objective, wrap_loss(objective, ranks, torch.device("cpu")), rank, WORLD)
    torch.save({"state": objective.state_dict(), "metrics": metrics}, f"{folder}/rank{rank}.pt")
    torch.distributed.destroy_process_group()


def test_ddp_updates_equal_one_process_on_the_concatenated_batches(tmp_path):
    _fork(_ddp_worker, _free_port(), str(tmp_path))
    single = Objective()
    metrics = _train(single, single, 0, 1)
    ranks = [torch.load(tmp_path / f"rank{r}.pt") for r in range(WORLD)]
    for name, value in single.state_dict().items():
        assert torch.equal(ranks[0]["state"][name], ranks[1]["state"][name])  # in sync
        torch.testing.assert_close(ranks[0]["state"][name], value, rtol=1e-5, atol=1e-6)
    for step, expected in enumerate(metrics):
        # SIGReg is the global batch's on every rank; InfoNCE's ranks average to the global
        assert ranks[0]["metrics"][step]["loss_sigreg"] == pytest.approx(
            expected["loss_sigreg"], rel=1e-5
        )
        nce = sum(r["metrics"][step]["loss_nce"] for r in ranks) / WORLD
        assert nce == pytest.approx(expected["loss_nce"], rel=1e-5)


def _nce_worker(rank: int, port: int, folder: str) -> None:
    _join(rank, port)
    g = torch.Generator().manual_seed(2)
    a, b = torch.randn(8, 4, generator=g), torch.randn(8, 4, generator=g)
    values = {n: float(info_nce(a[rank::2], b[rank::2], negatives=n)) for n in ("global", "local")}
    torch.save(values, f"{folder}/rank{rank}.pt")
    torch.distributed.destroy_process_group()


def test_local_negatives_are_each_ranks_own_batch(tmp_path):
    _fork(_nce_worker, _free_port(), str(tmp_path))
    g = torch.Generator().manual_seed(2)
    a, b = torch.randn(8, 4, generator=g), torch.randn(8, 4, generator=g)
    values = [torch.load(tmp_path / f"rank{r}.pt") for r in range(WORLD)]
    assert sum(v["global"] for v in values) / WORLD == pytest.approx(float(info_nce(a, b)))
    for rank, v in enumerate(values):
        assert v["local"] == pytest.approx(float(info_nce(a[rank::2], b[rank::2])))
        assert v["local"] != pytest.approx(v["global"])


def _recipe_worker(rank: int, port: int, recipe: str, overrides: list[str], folder: str) -> None:
    from tcwm_rl.recipes import lewm, tcwm
    from tcwm_rl.recipes.config import compose_config

    _join(rank, port)
    module = {"lewm": lewm, "tcwm": tcwm}[recipe]
    result = module.run(compose_config(module.CONFIG_DIR, overrides=overrides))
    (Path(folder) / f"rank{rank}.json").write_text(json.dumps(result, default=str))


def _checkpoint_ranks(run: Path) -> tuple[int, int]:
    """The newest checkpoint's update count and the ranks whose RNG state it holds."""
    from torchrl.checkpoint import Checkpoint

    from tcwm_rl.loops import find_checkpoint

    path = find_checkpoint(run)
    loop = Checkpoint.read_component(path, "loop")
    return int(Checkpoint.manifest(path)["metadata"]["step"]), len(loop["rank_rng"])


def test_a_lewm_run_resumes_on_two_ranks_from_one_rank_and_evaluates_once(
    lewm_cfg, lewm_tiny, tmp_path
):
    from tcwm_rl.recipes import lewm

    lewm.run(lewm_cfg("train.steps=10"))  # one process
    run, out = tmp_path / "run", tmp_path / "ranks"
    out.mkdir()
    assert _checkpoint_ranks(run)[1] == 1
    evaluated = (run / "eval.json").stat().st_mtime_ns
    overrides = [*lewm_tiny, f"dataset.path={tmp_path / 'data'}", f"output_dir={run}"]
    overrides += ["train.steps=20", "resume=true"]
    _fork(_recipe_worker, _free_port(), "lewm", overrides, str(out))
    results = [json.loads((out / f"rank{r}.json").read_text()) for r in range(WORLD)]
    assert results[1] == {"rank": 1, "train_updates": 20}  # rank 1 trained, then left
    assert results[0]["train_updates"] == 20 and "planner" in results[0]  # rank 0 evaluated
    assert (run / "eval.json").stat().st_mtime_ns > evaluated
    steps, saved = _checkpoint_ranks(run)
    assert steps == 20 and saved == WORLD  # each rank's RNG, for the next resume
    lewm.run(lewm_cfg("train.steps=24", "resume=true"))  # and back on one rank
    assert _checkpoint_ranks(run)[0] == 24


def test_a_tcwm_run_trains_on_two_ranks_and_embeds_once(tcwm_tiny, tmp_path):
    overrides = [*tcwm_tiny, f"dataset.path={tmp_path / 'data'}", f"output_dir={tmp_path / 'run'}"]
    out = tmp_path / "ranks"
    out.mkdir()
    _fork(_recipe_worker, _free_port(), "tcwm", overrides, str(out))
    results = [json.loads((out / f"rank{r}.json").read_text()) for r in range(WORLD)]
    assert results[1]["rank"] == 1 and "planner" in results[0]
    assert len(list((tmp_path / "data" / "embeddings").iterdir())) == 1  # one cache, no leftover


def test_shares_are_disjoint_and_cover_the_episodes():
    episodes = torch.arange(7)
    shares = [shard_episodes(episodes, Ranks(r, 3)) for r in range(3)]
    assert sorted(torch.cat(shares).tolist()) == list(range(7))
    assert shard_episodes(episodes, SINGLE).tolist() == list(range(7))
    with pytest.raises(DatasetError, match="at most 7"):
        shard_episodes(episodes, Ranks(0, 8))


def test_each_rank_samples_with_its_own_seed_and_rank_0_as_one_process():
    seeds = {rank_seed(1, Ranks(r, 4)) for r in range(4)}
    assert len(seeds) == 4 and rank_seed(1, Ranks(0, 4)) == 1


def test_bad_backends_are_named(monkeypatch, lewm_cfg):
    from tcwm_rl.recipes import lewm
    from tcwm_rl.recipes.config import ConfigError

    assert start_distributed(torch.device("cpu"), "nccl") is SINGLE  # one process: unused
    monkeypatch.setenv("WORLD_SIZE", "2")
    with pytest.raises(ValueError, match="distributed.backend=nccl needs CUDA"):
        start_distributed(torch.device("cpu"), "nccl")
    with pytest.raises(ValueError, match="distributed.backend must be one of"):
        start_distributed(torch.device("cpu"), "mpi")
    with pytest.raises(ConfigError, match="distributed.backend=nccl"):
        lewm.run(lewm_cfg("distributed.backend=nccl", "device=cpu"))


def _crash_worker(rank: int, port: int, folder: str) -> None:
    import time

    torch.set_num_threads(1)
    os.environ.update(RANK=str(rank), LOCAL_RANK=str(rank), WORLD_SIZE=str(WORLD))
    os.environ.update(MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port))
    ranks = start_distributed(torch.device("cpu"), timeout_s=5)
    if rank == 1:
        os._exit(1)  # a rank that dies without a word
    start = time.monotonic()
    try:
        any_rank(False, ranks)  # the next collective of the others
    except RuntimeError as err:
        (Path(folder) / "rank0.txt").write_text(f"{time.monotonic() - start:.1f} {err}")


def test_a_crashed_rank_stops_the_others_with_an_error_not_a_hang(tmp_path):
    context, port = mp.get_context("fork"), _free_port()  # no launcher that ends the others
    procs = [context.Process(target=_crash_worker, args=(r, port, str(tmp_path))) for r in (0, 1)]
    for proc in procs:
        proc.start()
    for proc in procs:
        proc.join(timeout=120)
    assert [p.exitcode for p in procs] == [0, 1]
    waited, message = (tmp_path / "rank0.txt").read_text().split(" ", 1)
    assert float(waited) < 60 and message  # the collective failed, within the timeout
