"""TC-WM perturbation analysis: in a trained TC-WM model, replace the aligned slice z^s and
then the context slice z^c of a frame's latent by those of a donor frame (the same episode,
``--gap`` model steps later) and show, over the image, where the decoded frozen embedding
changes. z^s should act on the agent and the object it moves.

    python recipes/tcwm.py frozen.output=grid frozen.feature_stride=8 output_dir=runs/tcwm_grid
    python -m benchmarks.tcwm_perturbation --run runs/tcwm_grid

Needs a run trained with ``frozen.output=grid`` on TwoRoom or PushT; a local feature map
(EfficientNet-Lite0 ``feature_stride`` 8, or DINOv2 patches) is what makes "where"
meaningful: the cells of EfficientNet's last map each see the whole frame. Regions come
from the pixels: the *agent's cells* hold a pixel off the frames' median background near the
agent's position (from proprio), in the frame or its donor; the *object's cells* hold one
farther from the agent (PushT's T block; TwoRoom has none). Reported for the frozen
embedding's own change from frame to donor (the reference), the whole latent swapped, each
slice swapped alone, and the swap split by ``ContextSplit`` (z^s with the part of z^c it
linearly predicts, then only the rest of z^c; the two add up to the whole swap): the share
of the change on each region (uniform is the region's share of cells) and the size of the
change relative to swapping the whole latent. Writes
``benchmarks/results/tcwm_perturbation.{json,md,png}`` (``--tag`` adds a suffix).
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

from benchmarks.machine import machine_description
from tcwm_rl.diagnostics import ContextSplit, decoded_change, swap_slice
from tcwm_rl.recipes import evaluate
from tcwm_rl.recipes.goal import prepare_dataset

ROOT = Path(__file__).resolve().parent.parent
RESULTS = ROOT / "benchmarks" / "results"
FOREGROUND_THRESHOLD = 60.0  # summed |RGB - background| (0..765) that counts as "not background"
AGENT_RADIUS = 0.08  # image fraction around the agent's centre that counts as the agent
# The agent's centre in the image (fractions, x right, y down) from each env's proprio.
AGENT_POSITION = {
    "tworoom": lambda p: torch.stack([p[:, 0], 1 - p[:, 1]], -1),  # proprio y points up
    "pusht": lambda p: p[:, :2],  # proprio = agent position / arena size, y down
}


def frame_pairs(episode: torch.Tensor, gap: int, limit: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Row indices ``(frames, donors)``: each donor is its frame ``gap`` rows later in the same
    episode (rows of one episode are consecutive)."""
    first = torch.arange(len(episode) - gap)
    first = first[episode[first] == episode[first + gap]]
    step = max(1, len(first) // limit)  # spread the pairs over every episode analysed
    first = first[::step][:limit]
    return first, first + gap


def moving_regions(
    pixels: torch.Tensor, agent_xy: torch.Tensor, grid_hw: tuple[int, int]
) -> dict[str, torch.Tensor]:
    """``{"agent", "object"}`` -> ``[N, cells]`` bool: grid cells holding a pixel away from the
    frames' median background within ``AGENT_RADIUS`` of the agent (``agent_xy [N, 2]``,
    image fractions, x right, y down), and cells holding one farther away (what it moves)."""
    frames = pixels.float()
    away = (frames - frames.median(0).values).abs().sum(1) > FOREGROUND_THRESHOLD  # [N, H, W]
    height, width = away.shape[-2:]
    ys = (torch.arange(height) + 0.5) / height
    xs = (torch.arange(width) + 0.5) / width
    dx = xs[None, None, :] - agent_xy[:, 0, None, None]
    dy = ys[None, :, None] - agent_xy[:, 1, None, None]
    near = dx**2 + dy**2 < AGENT_RADIUS**2

    def cells(mask: torch.Tensor) -> torch.Tensor:
        return F.adaptive_max_pool2d(mask[:, None].float(), grid_hw).flatten(1) > 0

    return {"agent": cells(away & near), "object": cells(away & ~near)}


def pair_regions(regions: dict[str, torch.Tensor], frames, donors) -> dict[str, torch.Tensor]:
    """A pair's regions: the agent's cells in either frame; the object's, minus the agent's."""
    agent = regions["agent"][frames] | regions["agent"][donors]
    obj = (regions["object"][frames] | regions["object"][donors]) & ~agent
    return {"agent": agent, "object": obj}


def summarise(
    change: torch.Tensor, regions: dict[str, torch.Tensor], reference: torch.Tensor
) -> dict:
    """``change [N, cells]``: its share on each region and its mean size relative to
    ``reference``."""
    total = change.sum(1).clamp_min(1e-12)
    shares = {
        f"share_on_{k}": float(((change * r).sum(1) / total).mean()) for k, r in regions.items()
    }
    size = float(change.sum(1).mean() / reference.sum(1).mean().clamp_min(1e-12))
    return {**shares, "relative_size": size}


@torch.no_grad()
def change_maps(world_model, pixels: torch.Tensor, proprio: torch.Tensor, fit_rows) -> tuple:
    """``pixels``/``proprio`` hold ``n`` frames then their ``n`` donors. Returns the per-cell
    change maps ``{name: [n, cells]}`` (the frozen embedding's own change, then each swap,
    ``ContextSplit`` fitted on ``fit_rows``) and ``{"context_explained_by_aligned",
    "reconstruction_r2"}`` over the analysed frames."""
    encoder = world_model.encoder.module
    cells = int(torch.Size(encoder.frozen.grid_hw).numel())
    n = len(pixels) // 2
    donor_of = torch.cat([torch.arange(n, 2 * n), torch.arange(n)])  # frame <-> donor
    aligned, context = encoder.projection.aligned_slice, encoder.projection.context_slice
    embedding = encoder.embed(pixels).reshape(2 * n, cells, -1)
    latents = world_model.encode_obs(pixels, proprio)
    fit = world_model.encode_obs(fit_rows["pixels"], fit_rows["proprio"])
    split = ContextSplit.fit(fit, aligned, context)
    perturbed = {
        "whole latent": latents[donor_of],
        "z^s": swap_slice(latents, donor_of, aligned),
        "z^c": swap_slice(latents, donor_of, context),
        "z^s + the context it predicts": split.swap_aligned(latents, donor_of),
        "z^c residual": split.swap_residual(latents, donor_of),
    }
    maps = {"frozen embedding (reference)": (embedding[n:] - embedding[:n]).norm(dim=-1)}
    for name, swapped in perturbed.items():
        maps[name] = decoded_change(world_model, latents, swapped, cells)[:n]
    decoded = world_model.decoder.module(latents).reshape(embedding.shape)
    residual = ((decoded - embedding) ** 2).sum()
    total = ((embedding - embedding.mean(0)) ** 2).sum()
    stats = {
        "context_explained_by_aligned": split.explained(latents),
        "reconstruction_r2": float(1 - residual / total),
    }
    return maps, stats


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--run", type=Path, required=True)
    parser.add_argument("--pairs", type=int, default=256, help="held-out frame pairs analysed")
    parser.add_argument("--gap", type=int, default=2, help="model steps from frame to donor")
    parser.add_argument(
        "--fit-frames",
        type=int,
        default=4000,
        help="training frames the context split is fitted on",
    )
    parser.add_argument("--tag", default="", help="suffix of the result files")
    parser.add_argument("--out", type=Path, default=RESULTS)
    args = parser.parse_args(argv)
    torch.manual_seed(0)
    cfg = evaluate.load_run_config(args.run, [])
    if cfg.frozen.output != "grid":
        sys.exit(f"{args.run} was trained with frozen.output={cfg.frozen.output}; need grid.")
    if cfg.env not in AGENT_POSITION:
        sys.exit(
            f"tcwm_perturbation: the agent's image position is known for "
            f"{sorted(AGENT_POSITION)}, not {cfg.env!r}."
        )
    dataset = prepare_dataset(cfg, collect=False)
    world_model = evaluate.load_world_model(cfg, args.run, dataset).eval()
    grid_hw = tuple(world_model.encoder.module.frozen.grid_hw)
    train_eps, held_out = dataset.split(cfg.dataset.holdout)
    rows = dataset.rows_of(held_out)
    frames, donors = frame_pairs(rows["episode"], args.gap, args.pairs)
    pixels = rows["pixels"][torch.cat([frames, donors])]
    proprio = rows["proprio"][torch.cat([frames, donors])]
    fit_rows = dataset.rows_of(train_eps)
    fit_rows = fit_rows[:: max(1, len(fit_rows) // args.fit_frames)][: args.fit_frames]
    maps, stats = change_maps(world_model, pixels, proprio, fit_rows)
    n = len(frames)
    agent_xy = AGENT_POSITION[cfg.env](rows["proprio"])
    regions = pair_regions(moving_regions(rows["pixels"], agent_xy, grid_hw), frames, donors)
    summary = {name: summarise(m, regions, maps["whole latent"]) for name, m in maps.items()}
    payload = {
        "machine": machine_description(),
        "run": str(args.run),
        "env": cfg.env,
        "frozen": dict(cfg.frozen),
        "training": {
            "latent_dim": cfg.model.latent_dim,
            "aligned_dim": cfg.model.aligned_dim,
            "updates": cfg.train.steps,
            "dataset_episodes": cfg.dataset.episodes,
            "lr": cfg.optim.lr,
            "projection_lr": cfg.optim.get("projection_lr"),
            "align_coef": cfg.loss.align_coef,
        },
        "grid": list(grid_hw),
        "pairs": n,
        "gap": args.gap,
        "uniform_share": {k: float(r.float().mean()) for k, r in regions.items()},
        **stats,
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
    fig, axes = plt.subplots(
        len(examples), len(columns), figsize=(1.8 * len(columns), 5.6), dpi=110
    )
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
                ax.set_title(title.replace(" (", "\n(").replace(" + ", "\n+ "), fontsize=7)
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
        "Model: " + ", ".join(f"{k} {v}" for k, v in payload["training"].items()) + ".\n\n"
        "Each frame's slice is replaced by its donor's (the same episode, later). The agent's "
        "cells (a pixel off the background near the agent, in the frame or its donor) hold "
        f"{100 * payload['uniform_share']['agent']:.0f}% of the cells and the object's (off "
        f"the background, away from the agent) {100 * payload['uniform_share']['object']:.0f}"
        "%: the shares a change spread uniformly would put there. The decoder reconstructs the held-out "
        f"frames' embedding with R^2 {payload['reconstruction_r2']:.2f}; z^s linearly "
        f"predicts {100 * payload['context_explained_by_aligned']:.0f}% of z^c's variance, "
        "and where it predicts much of it the raw swaps of z^s and z^c partly cancel in the "
        "decoder (sizes above 1): the split rows (z^s with the context it predicts; the rest "
        "of z^c) are then the ones to read.\n\n"
        "| change map | share on the agent's cells | share on the object's cells | "
        "size (whole latent = 1) |\n|---|---:|---:|---:|\n"
        + "".join(
            f"| {k} | {100 * v['share_on_agent']:.0f}% | {100 * v['share_on_object']:.0f}% | "
            f"{v['relative_size']:.2f} |\n"
            for k, v in payload["maps"].items()
        )
        + "\nIn the figure the maps of one pair (a row) share one colour scale from 0, so a "
        "dim map is a small change.\n\n"
        f"![perturbation]({stem}.png)\n"
    )


if __name__ == "__main__":
    main()
