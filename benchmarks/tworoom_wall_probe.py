"""TwoRoom wall probe: does a trained goal world model (LeWM or TC-WM run folder) know the wall?

From an agent standing still (its history frames all the same) the model predicts one model
step under a full push (5 env actions); the predicted latent is read back as a position by
its nearest neighbour among the encoded frames of a 0.01 grid over the arena. Three probe
sets, each against the env's true outcome:

- *wall*: starts 0.03-0.10 in front of the wall away from the door, pushing into it; the
  agent really stops at the face. Reported: the share predicted on the other side of the
  wall (through it) and the mean position error.
- *door*: starts in front of the door pushing through it; the agent really crosses.
- *open*: starts and pushes in one room that stay clear of the wall.

    python -m benchmarks.tworoom_wall_probe --runs runs/bench_goal/lewm/tworoom-s1

Rows merge into ``benchmarks/results/tworoom_wall_probe.json`` (keyed by the run folder as
given; ``--label`` describes it) and a Markdown table.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import torch

from benchmarks.results_file import merge_row, write_table
from tcwm_rl.data import ActionNormalizer
from tcwm_rl.envs.tworoom import TwoRoomEnv, TwoRoomGeometry
from tcwm_rl.models import LatentWorldModel
from tcwm_rl.recipes import evaluate
from tcwm_rl.recipes.goal import prepare_dataset

ROOT = Path(__file__).resolve().parent.parent
RESULTS = ROOT / "benchmarks" / "results"
GRID_STEP = 0.01


def probe_sets(geometry: TwoRoomGeometry) -> dict[str, list[tuple[np.ndarray, np.ndarray]]]:
    """``{name: [(start [2], unit push [2]), ...]}`` for the wall, door and open probes."""
    away = [
        y
        for y in np.linspace(0.05, 0.95, 19)
        if not geometry.door_lo - 0.05 < y < geometry.door_hi + 0.05
    ]
    door = np.linspace(geometry.door_lo + 0.03, geometry.door_hi - 0.03, 5)
    sets: dict[str, list] = {"wall": [], "door": [], "open": []}
    for side in (-1, 1):
        push = np.array([-side, 0.0])
        for gap in (0.03, 0.06, 0.10):
            x = geometry.wall_x + side * (geometry.wall_thickness / 2 + gap)
            sets["wall"] += [(np.array([x, y]), push) for y in away]
            sets["door"] += [(np.array([x, y]), push) for y in door]
        x_far = 0.1 if side < 0 else 0.9
        for y in (0.15, 0.5, 0.85):
            for push_open in ((0, 1), (0, -1), (-side, 0), (-side * 0.7, 0.7)):
                start, unit = np.array([x_far, y]), np.array(push_open, float)
                sets["open"].append((start, unit))
    return sets


def true_end(env: TwoRoomEnv, start: np.ndarray, unit: np.ndarray, frame_skip: int) -> np.ndarray:
    env.reset(options={"state": start})
    for _ in range(frame_skip):
        env.step(unit.astype(np.float32))
    return env.get_state().copy()


def encode_states(
    env: TwoRoomEnv, world_model: LatentWorldModel, states: np.ndarray
) -> torch.Tensor:
    frames = np.stack([env.render_state(s) for s in states])
    with torch.no_grad():
        return world_model.encode_obs(torch.from_numpy(frames).permute(0, 3, 1, 2).contiguous())


def predicted_ends(
    env: TwoRoomEnv,
    world_model: LatentWorldModel,
    probes: list[tuple[np.ndarray, np.ndarray]],
    frame_skip: int,
    grid: np.ndarray,
    bank: torch.Tensor,
    normalizer: ActionNormalizer | None = None,
) -> np.ndarray:
    """Nearest grid position to the predicted latent after one push block, per probe (the
    blocks z-scored with the run's ``normalizer`` when it trained on z-scored actions)."""
    starts = np.stack([s for s, _ in probes])
    latent = encode_states(env, world_model, starts)
    block = torch.tensor(np.stack([np.tile(u, frame_skip) for _, u in probes]), dtype=torch.float32)
    past = world_model.history - 1
    past_z = latent.unsqueeze(1).expand(-1, past, -1) if past else None
    past_a = torch.zeros(len(probes), past, block.shape[-1]) if past else None  # standing still
    if normalizer is not None:  # the model's action space
        block = normalizer.normalize(block)
        past_a = normalizer.normalize(past_a) if past else None
    with torch.no_grad():
        end = world_model.rollout(latent, block.unsqueeze(1), past_z, past_a)[:, -1]
    return grid[torch.cdist(end, bank).argmin(-1).numpy()]


def probe_run(run_dir: Path) -> dict:
    cfg = evaluate.load_run_config(run_dir, [])
    if cfg.env != "tworoom":
        raise SystemExit(f"tworoom_wall_probe: {run_dir} is a {cfg.env!r} run; give a tworoom run.")
    dataset = prepare_dataset(cfg, collect=False)
    world_model = evaluate.load_world_model(cfg, run_dir, dataset).eval()
    normalizer = evaluate.load_action_normalizer(cfg, run_dir)
    env = TwoRoomEnv(image_size=cfg.model.image_size)
    geometry, frame_skip = env.geometry, cfg.dataset.frame_skip
    axis = np.arange(0.0, 1.0 + 1e-9, GRID_STEP)
    grid = np.array([[x, y] for x in axis for y in axis if not geometry.in_wall(np.array([x, y]))])
    bank = torch.cat(
        [encode_states(env, world_model, grid[i : i + 512]) for i in range(0, len(grid), 512)]
    )
    row: dict = {
        "run": run_dir.as_posix(),
        "recipe": cfg.recipe,
        "policy": cfg.dataset.policy or "expert",
    }
    for name, probes in probe_sets(geometry).items():
        predicted = predicted_ends(env, world_model, probes, frame_skip, grid, bank, normalizer)
        true = np.stack([true_end(env, s, u, frame_skip) for s, u in probes])
        start_side = np.array([geometry.side(s) for s, _ in probes])
        crossed = np.array([geometry.side(p) for p in predicted]) * start_side < 0
        row[name] = {
            "probes": len(probes),
            "predicted_crossing": float(crossed.mean()),
            "true_crossing": float(
                (np.array([geometry.side(t) for t in true]) * start_side < 0).mean()
            ),
            "mean_error": float(np.linalg.norm(predicted - true, axis=-1).mean()),
        }
    return row


def table(rows: list[dict]) -> str:
    lines = [
        "| run | label | recipe | collection policy | wall: predicted through (true 0%) | wall error | "
        "door: predicted crossing (true 100%) | door error | open error |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        w, d, o = r["wall"], r["door"], r["open"]
        lines.append(
            f"| {r['run']} | {r.get('label', '')} | {r['recipe']} | {r['policy']} | "
            f"{100 * w['predicted_crossing']:.0f}% | {w['mean_error']:.3f} | "
            f"{100 * d['predicted_crossing']:.0f}% | {d['mean_error']:.3f} | {o['mean_error']:.3f} |"
        )
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--runs", nargs="+", type=Path, required=True, help="tworoom run folders")
    parser.add_argument("--label", default="", help="a few words on the runs, for the table")
    parser.add_argument("--results", type=Path, default=RESULTS / "tworoom_wall_probe.json")
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    payload = {}
    for run_dir in args.runs:
        row = {**probe_run(run_dir), "label": args.label}
        payload = merge_row(args.results, row, lambda r, run=row["run"]: r["run"] == run)
    print(write_table(args.results, "TwoRoom wall probe", payload, table(payload["runs"])))


if __name__ == "__main__":
    main()
