"""HDF5 import benchmark: generate a stable-worldmodel HDF5 file of a given size (random
224x224 uint8 frames, 2-d actions with the NaN last action ``World.collect`` leaves, proprio
and state, episodes of 80-120 env steps, chunked one row per chunk as the reference's
``HDF5Writer`` writes), import it into a dataset folder (``tcwm_rl.data.import_hdf5``) in a
subprocess with one torch thread, and report its wall time and peak RSS. Target: a 1 GB file
imports within 2 GB of memory.

    python -m benchmarks.hdf5_import                 # 1 GB, PushT-sized frames
    python -m benchmarks.hdf5_import --gb 0.1 --workdir DIR

The generated file and the imported folder are written under ``--workdir`` (the system's
temporary folder by default) and deleted afterwards. The file is imported right after it is
written, so it is read from the page cache. Rows merge into
``benchmarks/results/hdf5_import.json`` (keyed by size and settings) and a Markdown table.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from benchmarks.results_file import merge_row, write_table

ROOT = Path(__file__).resolve().parent.parent
RESULTS = ROOT / "benchmarks" / "results" / "hdf5_import.json"
ACTION_DIM, PROPRIO_DIM, STATE_DIM = 2, 4, 7  # PushT's in stable-worldmodel


def write_source(path: Path, gigabytes: float, image_size: int, seed: int = 0) -> dict:
    """Write the HDF5 file episode by episode (bounded memory); its row and episode counts."""
    import h5py

    rng = np.random.default_rng(seed)
    frame_bytes = image_size * image_size * 3
    rows_wanted = int(np.ceil(gigabytes * 1e9 / frame_bytes))
    shapes = {
        "pixels": ((image_size, image_size, 3), np.uint8),
        "action": ((ACTION_DIM,), np.float32),
        "proprio": ((PROPRIO_DIM,), np.float32),
        "state": ((STATE_DIM,), np.float32),
    }
    lengths = []
    with h5py.File(path, "w", libver="latest") as f:
        for name, (shape, dtype) in shapes.items():
            f.create_dataset(
                name, shape=(0, *shape), maxshape=(None, *shape), dtype=dtype, chunks=(1, *shape)
            )
        while sum(lengths) < rows_wanted:
            length = int(min(rng.integers(80, 121), rows_wanted - sum(lengths)))
            start = sum(lengths)
            for name, (shape, dtype) in shapes.items():
                if dtype == np.uint8:
                    data = rng.integers(0, 256, (length, *shape), dtype=np.uint8)
                else:
                    data = rng.uniform(-1, 1, (length, *shape)).astype(dtype)
                if name == "action":
                    data[-1] = np.nan
                f[name].resize(start + length, axis=0)
                f[name][start:] = data
            lengths.append(length)
        f["ep_len"] = np.array(lengths, np.int32)
        f["ep_offset"] = np.concatenate([[0], np.cumsum(lengths)[:-1]]).astype(np.int64)
    return {"rows": sum(lengths), "source_episodes": len(lengths)}


def import_child(args: argparse.Namespace) -> None:
    """The measured process: import, then print wall time and memory as JSON."""
    import torch

    from tcwm_rl.data import import_hdf5

    torch.set_num_threads(1)
    after_imports = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    start = time.perf_counter()
    meta = import_hdf5(
        args.child_src,
        args.child_out,
        env=args.env,
        frame_skip=args.frame_skip,
        image_size=args.image_size,
        every_phase=not args.aligned,
        progress=False,
    )
    wall = time.perf_counter() - start
    print(
        json.dumps(
            {
                "wall_s": round(wall, 1),
                "rss_after_imports_mb": round(after_imports / 1024),
                "peak_rss_mb": round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024),
                "episodes": meta.num_episodes,
                "model_steps": meta.num_steps,
                "complete": meta.complete,
            }
        )
    )


def run(args: argparse.Namespace) -> dict:
    load = round(os.getloadavg()[0], 1)  # other work on the machine when it started
    work = Path(tempfile.mkdtemp(prefix="hdf5_import_bench.", dir=args.workdir))
    try:
        src = work / "source.h5"
        start = time.perf_counter()
        counts = write_source(src, args.gb, args.image_size)
        write_s = time.perf_counter() - start
        cmd = [sys.executable, "-m", "benchmarks.hdf5_import", "--child-src", str(src)]
        cmd += ["--child-out", str(work / "out"), "--env", args.env]
        cmd += ["--frame-skip", str(args.frame_skip), "--image-size", str(args.image_size)]
        cmd += ["--aligned"] if args.aligned else []
        proc = subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT)
        if proc.returncode != 0:
            raise RuntimeError(f"{' '.join(cmd)} failed:\n{proc.stderr[-3000:]}")
        measured = json.loads(proc.stdout.strip().splitlines()[-1])
        file_gb = src.stat().st_size / 1e9
    finally:
        shutil.rmtree(work, ignore_errors=True)
    return {
        "file_gb": round(file_gb, 3),
        **counts,
        "image_size": args.image_size,
        "frame_skip": args.frame_skip,
        "every_phase": not args.aligned,
        "env": args.env,
        "write_s": round(write_s, 1),
        **measured,
        "mb_per_s": round(file_gb * 1e3 / measured["wall_s"], 1),
        "load_avg": load,
        "command": "python -m benchmarks.hdf5_import " + " ".join(sys.argv[1:]),
    }


def table(rows: list[dict]) -> str:
    lines = [
        "Source file read from the page cache (written just before); 1 torch thread; peak RSS "
        "of the importing process (getrusage), next to its RSS after importing its modules.",
        "",
        "| file GB | env steps (episodes) | image | frame skip | every phase | imported episodes "
        "| model steps | import s | MB/s | RSS after imports MB | peak RSS MB | load avg |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        lines.append(
            f"| {r['file_gb']} | {r['rows']} ({r['source_episodes']}) | {r['image_size']} "
            f"| {r['frame_skip']} | {r['every_phase']} | {r['episodes']} | {r['model_steps']} "
            f"| {r['wall_s']} | {r['mb_per_s']} | {r['rss_after_imports_mb']} "
            f"| {r['peak_rss_mb']} | {r.get('load_avg', '-')} |"
        )
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--gb", type=float, default=1.0, help="size of the generated file")
    parser.add_argument("--image-size", type=int, default=224)
    parser.add_argument("--frame-skip", type=int, default=5)
    parser.add_argument("--env", default="pusht", help="goal env named in the dataset")
    parser.add_argument("--aligned", action="store_true", help="phase 0 only (every_phase=False)")
    parser.add_argument("--workdir", default=None, help="where the temporary files go")
    parser.add_argument("--child-src", help=argparse.SUPPRESS)
    parser.add_argument("--child-out", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.child_src:
        import_child(args)
        return
    row = run(args)
    keys = ("file_gb", "image_size", "frame_skip", "every_phase", "env")
    payload = merge_row(RESULTS, row, lambda r: all(r.get(k) == row[k] for k in keys))
    print(write_table(RESULTS, "HDF5 import benchmark", payload, table(payload["runs"])))


if __name__ == "__main__":
    main()
