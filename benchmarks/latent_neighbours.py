"""What a trained goal world model's latent tells apart, field by field of the env's state.

For a LeWM or TC-WM run folder: every frame of its dataset is encoded; each held-out frame's
nearest training latent (Euclidean, the metric the goal cost plans with) is looked up, and
the median error of that neighbour's state to the frame's is reported per state field
(PushT: agent and block position in px, block angle in rad; TwoRoom: the agent; Reacher:
both joint angles) next to chance (a random training frame). A field the latent encodes has
a neighbour error far below chance; one it ignores sits at chance, and a planner steering
latents to a goal's cannot steer it. ``after H steps`` does the same for the latent the
model predicts ``H`` model steps ahead from a held-out frame under the dataset's own
actions: what the planner sees at the end of its horizon.

    python -m benchmarks.latent_neighbours --runs runs/bench_goal/lewm/pusht-s1 --label "..."

Rows merge into ``benchmarks/results/latent_neighbours.json`` (keyed by the run folder as
given) and a Markdown table.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import torch

from benchmarks.results_file import merge_row, write_table
from tcwm_rl.diagnostics import StateField, neighbour_state_errors
from tcwm_rl.recipes import evaluate
from tcwm_rl.recipes.goal import prepare_dataset

ROOT = Path(__file__).resolve().parent.parent
RESULTS = ROOT / "benchmarks" / "results"
FIELDS = {
    "pusht": {
        "agent px": StateField((0, 1)),
        "block px": StateField((2, 3)),
        "block angle rad": StateField((4,), angle=True),
    },
    "tworoom": {"agent": StateField((0, 1))},
    "reacher": {
        "shoulder rad": StateField((0,), angle=True),
        "wrist rad": StateField((1,), angle=True),
    },
}


@torch.no_grad()
def probe_run(run_dir: Path, horizon: int, max_queries: int) -> dict:
    cfg = evaluate.load_run_config(run_dir, [])
    if cfg.env not in FIELDS:
        raise SystemExit(
            f"latent_neighbours: no state fields for env {cfg.env!r}; known: {list(FIELDS)}."
        )
    dataset = prepare_dataset(cfg, collect=False)
    world_model = evaluate.load_world_model(cfg, run_dir, dataset).eval()
    steps, length = dataset.steps, dataset.meta.episode_steps
    keys = world_model.encoder.in_keys
    latents = torch.cat(
        [
            world_model.encode_obs(*(steps[key][i : i + 1024] for key in keys))
            for i in range(0, len(steps), 1024)
        ]
    )
    states = steps["state"].double()
    train_eps, held_out = dataset.split(cfg.dataset.holdout)
    train_rows = dataset.row_index(train_eps)
    generator = torch.Generator().manual_seed(0)
    starts = torch.cat([e * length + torch.arange(length - horizon) for e in held_out])
    starts = starts[torch.randperm(len(starts), generator=generator)[:max_queries]]
    actions = torch.stack([steps["action"][starts + k] for k in range(horizon)], dim=1)
    predicted = world_model.rollout(latents[starts], actions)[:, -1]
    fields = FIELDS[cfg.env]
    ref_latents, ref_states = latents[train_rows], states[train_rows]
    frames = neighbour_state_errors(
        latents[starts], ref_latents, states[starts], ref_states, fields
    )
    ahead = neighbour_state_errors(
        predicted, ref_latents, states[starts + horizon], ref_states, fields
    )
    return {
        "run": run_dir.as_posix(),
        "recipe": cfg.recipe,
        "env": cfg.env,
        "queries": len(starts),
        "horizon": horizon,
        "fields": {
            name: {**frames[name], "after_horizon": ahead[name]["neighbour"]} for name in fields
        },
    }


def table(rows: list[dict]) -> str:
    lines = [
        "| run | label | env | field | neighbour of a held-out frame | neighbour after H steps "
        "| chance | H |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        for name, f in r["fields"].items():
            lines.append(
                f"| {r['run']} | {r.get('label', '')} | {r['env']} | {name} | "
                f"{f['neighbour']:.2f} | {f['after_horizon']:.2f} | {f['chance']:.2f} | "
                f"{r['horizon']} |"
            )
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--runs", nargs="+", type=Path, required=True, help="goal run folders")
    parser.add_argument("--label", default="", help="a few words on the runs, for the table")
    parser.add_argument("--horizon", type=int, default=5, help="model steps predicted ahead")
    parser.add_argument("--max-queries", type=int, default=1000, help="held-out frames probed")
    parser.add_argument("--results", type=Path, default=RESULTS / "latent_neighbours.json")
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    payload = {}
    for run_dir in args.runs:
        row = {**probe_run(run_dir, args.horizon, args.max_queries), "label": args.label}
        payload = merge_row(args.results, row, lambda r, run=row["run"]: r["run"] == run)
    print(write_table(args.results, "Latent nearest neighbours", payload, table(payload["runs"])))


if __name__ == "__main__":
    main()
