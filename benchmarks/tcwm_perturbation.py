"""TC-WM perturbation analysis: in a trained TC-WM model, replace the aligned slice z^s and
then the context slice z^c of a frame's latent by those of a donor frame (the same episode,
``--gap`` model steps later) and show, over the image, where the decoded frozen embedding
changes. z^s should act on the agent and the object it moves.

    python recipes/tcwm.py frozen.output=grid frozen.feature_stride=8 output_dir=runs/tcwm_grid
    python benchmarks/tcwm_perturbation.py --run runs/tcwm_grid

Needs a run trained with ``frozen.output=grid``; a local feature map (EfficientNet-Lite0
``feature_stride`` 8, or DINOv2 patches) is what makes "where" meaningful: the cells of
EfficientNet's last map each see the whole frame. The *moving region* of a pair is every
grid cell holding a pixel that differs from the frames' median background, in the frame or
in its donor (the agent and what it pushes; env-agnostic). Reported for the frozen
embedding's own change from frame to donor (the reference), the whole latent swapped, and
each slice swapped: the share of the change that falls on the moving region (uniform is the
region's share of cells) and the size of the change relative to swapping the whole latent.
Writes ``benchmarks/results/tcwm_perturbation.{json,md,png}`` (``--tag`` adds a suffix).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import torch
import torch.nn.functional as F
from machine import machine_description

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "recipes"))
import evaluate  # noqa: E402

from tcwm_rl.diagnostics import reconstruction_sensitivity  # noqa: E402
from tcwm_rl.goal_recipe import prepare_dataset  # noqa: E402

RESULTS = ROOT / "benchmarks" / "results"
FOREGROUND_THRESHOLD = 60.0  # summed |RGB - background| (0..765) that counts as "not background"


def frame_pairs(episode: torch.Tensor, gap: int, limit: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Row indices ``(frames, donors)``: each donor is its frame ``gap`` rows later in the same
    episode (rows of one episode are consecutive)."""
    first = torch.arange(len(episode) - gap)
    first = first[episode[first] == episode[first + gap]]
    step = max(1, len(first) // limit)  # spread the pairs over every episode analysed
    first = first[::step][:limit]
    return first, first + gap


def moving_region(pixels: torch.Tensor, grid_hw: tuple[int, int]) -> torch.Tensor:
    """``[N, cells]`` bool: grid cells with a pixel away from the median background."""
    frames = pixels.float()
    away = (frames - frames.median(0).values).abs().sum(1, keepdim=True) > FOREGROUND_THRESHOLD
    return F.adaptive_max_pool2d(away.float(), grid_hw).flatten(1) > 0


def summarise(change: torch.Tensor, region: torch.Tensor, reference: torch.Tensor) -> dict:
    """``change [N, cells]``: share on ``region`` and mean size relative to ``reference``."""
    total = change.sum(1).clamp_min(1e-12)
    return {
        "share_on_moving_region": float(((change * region).sum(1) / total).mean()),
        "relative_size": float(change.sum(1).mean() / reference.sum(1).mean().clamp_min(1e-12)),
    }


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--run", type=Path, required=True)
    parser.add_argument("--pairs", type=int, default=256, help="held-out frame pairs analysed")
    parser.add_argument("--gap", type=int, default=2, help="model steps from frame to donor")
    parser.add_argument("--tag", default="", help="suffix of the result files")
    parser.add_argument("--out", type=Path, default=RESULTS)
    args = parser.parse_args(argv)
    torch.manual_seed(0)
    cfg = evaluate.load_run_config(args.run, [])
    if cfg.frozen.output != "grid":
        sys.exit(f"{args.run} was trained with frozen.output={cfg.frozen.output}; need grid.")
    dataset = prepare_dataset(cfg, collect=False)
    world_model = evaluate.load_world_model(cfg, args.run, dataset).eval()
    encoder = world_model.encoder.module
    grid_hw = tuple(encoder.frozen.grid_hw)
    cells = grid_hw[0] * grid_hw[1]
    _, held_out = dataset.split(cfg.dataset.holdout)
    rows = dataset.rows_of(held_out)
    frames, donors = frame_pairs(rows["episode"], args.gap, args.pairs)
    pixels = rows["pixels"][torch.cat([frames, donors])]
    proprio = rows["proprio"][torch.cat([frames, donors])]
    n = len(frames)
    donor_of = torch.cat([torch.arange(n, 2 * n), torch.arange(n)])  # frame <-> donor
    projection = encoder.projection
    parts = {
        "whole latent": slice(0, projection.latent_dim),
        "z^s": projection.aligned_slice,
        "z^c": projection.context_slice,
    }
    maps = {
        name: reconstruction_sensitivity(world_model, pixels, proprio, part, cells, donor_of)[:n]
        for name, part in parts.items()
    }
    with torch.no_grad():
        embedding = encoder.embed(pixels).reshape(2 * n, cells, -1)
    maps = {"frozen embedding (reference)": (embedding[n:] - embedding[:n]).norm(dim=-1), **maps}
    region_all = moving_region(rows["pixels"], grid_hw)
    region = region_all[frames] | region_all[donors]
    summary = {name: summarise(m, region, maps["whole latent"]) for name, m in maps.items()}
    payload = {
        "machine": machine_description(),
        "run": str(args.run),
        "env": cfg.env,
        "frozen": dict(cfg.frozen),
        "grid": list(grid_hw),
        "pairs": n,
        "gap": args.gap,
        "uniform_share_on_moving_region": float(region.float().mean()),
        "maps": summary,
    }
    stem = "tcwm_perturbation" + (f"_{args.tag}" if args.tag else "")
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / f"{stem}.json").write_text(json.dumps(payload, indent=1))
    plot(args.out / f"{stem}.png", pixels, n, maps, grid_hw)
    (args.out / f"{stem}.md").write_text(report(payload, cfg, args.run, stem))
    print(json.dumps(summary))


def plot(path: Path, pixels: torch.Tensor, n: int, maps: dict, grid_hw: tuple[int, int]) -> None:
    """Three example pairs (rows): the frame, its donor, then each change map over the frame."""
    examples = [0, n // 3, 2 * n // 3]
    columns = ["frame", "donor", *maps]
    fig, axes = plt.subplots(len(examples), len(columns), figsize=(2 * len(columns), 6), dpi=110)
    for row, i in enumerate(examples):
        frame = pixels[i].permute(1, 2, 0).numpy()
        extent = (0, frame.shape[1], frame.shape[0], 0)
        vmax = max(float(m[i].max()) for m in maps.values())
        for col, title in enumerate(columns):
            ax = axes[row, col]
            ax.imshow(pixels[n + i].permute(1, 2, 0).numpy() if title == "donor" else frame)
            if title in maps:
                heat = maps[title][i].reshape(grid_hw).numpy()
                ax.imshow(heat, cmap="magma", alpha=0.6, extent=extent, vmin=0, vmax=vmax)
            if row == 0:
                ax.set_title(title.replace(" (reference)", "\n(reference)"), fontsize=8)
            ax.axis("off")
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def report(payload: dict, cfg, run: Path, stem: str) -> str:
    frozen = cfg.frozen
    grid = payload["grid"]
    return (
        "# TC-WM perturbation analysis\n\n"
        f"Machine: {payload['machine']}\n\nRun: `{run}` ({cfg.env}, frozen {frozen.backend} "
        f"{frozen.output} at {frozen.input_size} px, feature stride "
        f"{frozen.get('feature_stride') or 'last map'}, grid {grid[0]}x{grid[1]}), "
        f"{payload['pairs']} held-out frame pairs {payload['gap']} model steps apart.\n\n"
        "Each frame's slice is replaced by its donor's (the same episode, later); the moving "
        "region (cells where either frame differs from the background) holds "
        f"{100 * payload['uniform_share_on_moving_region']:.0f}% of the cells, the share a "
        "change spread uniformly would put there.\n\n"
        "| change map | share on the moving region | size (whole latent = 1) |\n"
        "|---|---:|---:|\n"
        + "".join(
            f"| {k} | {100 * v['share_on_moving_region']:.0f}% | {v['relative_size']:.2f} |\n"
            for k, v in payload["maps"].items()
        )
        + "\nIn the figure the maps of one pair (a row) share one colour scale from 0, so a "
        "dim map is a small change.\n\n"
        f"![perturbation]({stem}.png)\n"
    )


if __name__ == "__main__":
    main()
