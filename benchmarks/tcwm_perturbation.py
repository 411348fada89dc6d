"""TC-WM perturbation analysis: perturb the aligned slice z^s and the context slice z^c of
a trained TC-WM model in turn (replace it by another frame's) and show, over the image,
where the decoded frozen embedding changes. z^s should act on the agent (and the object it
moves): where it is in this frame and in the donor frame.

    python recipes/tcwm.py frozen.output=grid frozen.input_size=128 output_dir=runs/tcwm_grid
    python benchmarks/tcwm_perturbation.py --run runs/tcwm_grid

Needs a run trained with ``frozen.output=grid`` on an env whose proprio is the agent's
position in [0, 1]^2 (TwoRoom). Reported per slice: the share of the change that falls on
the agent's patches (its patch in the frame and in the donor frame; uniform would be
2 / patches) and the Pearson correlation of the mean change map with the *motion map*
(per patch, the std of the frozen embedding over the frames). Writes
``benchmarks/results/tcwm_perturbation.{json,md,png}``.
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
from machine import machine_description

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "recipes"))
import evaluate  # noqa: E402

from tcwm_rl.diagnostics import reconstruction_sensitivity  # noqa: E402
from tcwm_rl.goal_recipe import prepare_dataset  # noqa: E402

RESULTS = ROOT / "benchmarks" / "results"


def agent_patches(proprio: torch.Tensor, grid_hw: tuple[int, int]) -> torch.Tensor:
    """Row-major patch index of the agent from positions in [0, 1]^2 (y up, row 0 on top)."""
    h, w = grid_hw
    col = (proprio[:, 0] * w).long().clamp(0, w - 1)
    row = ((1 - proprio[:, 1]) * h).long().clamp(0, h - 1)
    return row * w + col


def pearson(a: torch.Tensor, b: torch.Tensor) -> float:
    a, b = a - a.mean(), b - b.mean()
    return float((a * b).sum() / (a.norm() * b.norm()).clamp_min(1e-12))


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--run", type=Path, required=True)
    parser.add_argument("--frames", type=int, default=128, help="held-out frames analysed")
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
    _, held_out = dataset.split(cfg.dataset.holdout)
    rows = dataset.rows_of(held_out)[: args.frames]
    projection = encoder.projection
    donors = torch.roll(torch.arange(len(rows)), 1)
    maps = {
        name: reconstruction_sensitivity(
            world_model, rows["pixels"], rows["proprio"], part, grid_hw[0] * grid_hw[1], donors
        )
        for name, part in (("z^s", projection.aligned_slice), ("z^c", projection.context_slice))
    }
    patches = grid_hw[0] * grid_hw[1]
    agent = agent_patches(rows["proprio"], grid_hw)
    on_agent = torch.zeros(len(rows), patches, dtype=torch.bool)
    on_agent[torch.arange(len(rows)), agent] = True
    on_agent[torch.arange(len(rows)), agent[donors]] = True
    embedding = encoder.embed(rows["pixels"]).reshape(len(rows), patches, -1)
    motion = embedding.std(0).norm(dim=-1)  # [patches]
    moving = motion.topk(max(1, patches // 4)).indices
    summary = {
        name: {
            "corr_with_motion": pearson(m.mean(0), motion),
            "share_on_moving_quarter": float(m.mean(0)[moving].sum() / m.mean(0).sum()),
            "share_on_agent_patches": float(((m * on_agent).sum(1) / m.sum(1)).mean()),
        }
        for name, m in maps.items()
    }
    payload = {
        "machine": machine_description(),
        "run": str(args.run),
        "env": cfg.env,
        "frozen": dict(cfg.frozen),
        "grid": list(grid_hw),
        "frames": len(rows),
        "uniform_share_on_agent_patches": float(on_agent.sum(1).float().mean() / patches),
        "slices": summary,
        "motion_map": motion.tolist(),
    }
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "tcwm_perturbation.json").write_text(json.dumps(payload, indent=1))
    fig, axes = plt.subplots(1, 4, figsize=(9, 2.6), dpi=110)
    frame = rows["pixels"][0].permute(1, 2, 0).numpy()
    extent = (0, frame.shape[1], frame.shape[0], 0)
    panels = [("a frame", None), ("motion map", motion)]
    panels += [(f"perturb {name} (frame 0)", m[0]) for name, m in maps.items()]
    for ax, (title, heat) in zip(axes, panels, strict=True):
        ax.imshow(frame)
        if heat is not None:
            ax.imshow(heat.reshape(grid_hw).numpy(), cmap="magma", alpha=0.65, extent=extent)
        ax.set_title(title, fontsize=8)
        ax.axis("off")
    fig.tight_layout()
    fig.savefig(args.out / "tcwm_perturbation.png")
    (args.out / "tcwm_perturbation.md").write_text(
        "# TC-WM perturbation analysis\n\n"
        f"Machine: {payload['machine']}\n\nRun: `{args.run}` ({cfg.env}, frozen "
        f"{cfg.frozen.backend} {cfg.frozen.output} at {cfg.frozen.input_size} px, grid "
        f"{grid_hw[0]}x{grid_hw[1]}), {len(rows)} held-out frames.\n\n"
        "Each frame's slice is replaced by the next frame's (a donor); uniform change would put "
        f"{100 * payload['uniform_share_on_agent_patches']:.0f}% on the agent's patches.\n\n"
        "| perturbed slice | share on the agent's patches | correlation with the motion map | "
        "share on the most moving quarter |\n|---|---:|---:|---:|\n"
        + "".join(
            f"| {k} | {100 * v['share_on_agent_patches']:.0f}% | {v['corr_with_motion']:.2f} | "
            f"{100 * v['share_on_moving_quarter']:.0f}% |\n"
            for k, v in summary.items()
        )
        + "\nEach heat map in the figure is scaled to its own min-max; the share column says how "
        "uneven a map really is (25% = uniform over the 4 quarters).\n"
        + "\n![perturbation](tcwm_perturbation.png)\n"
    )
    print(json.dumps(summary))


if __name__ == "__main__":
    main()
