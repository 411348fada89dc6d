"""Pixel representation probe for TD-MPC2 runs: how much the pixel encoder's latent varies
across a run's replay-buffer frames, and how much of the reward a linear read-out finds in it.

    python -m benchmarks.pixel_representation --run runs/bench_pixels/dmc_cartpole-swingup-s1
    python -m benchmarks.pixel_representation --run RUN --train 1000 --every 200
    python -m benchmarks.pixel_representation --run RUN --train 1000 --conv-init torch
    python -m benchmarks.pixel_representation --run RUN --train 1000 --extra loss.consistency_coef=2

Without ``--train``: the checkpoint's own encoder. With ``--train N``: a fresh world model of
the run's config (plus ``--extra`` overrides) trained for N updates on the checkpoint's
replay buffer, measured every ``--every`` updates; on the buffer of a run checkpointed when
seeding ends, that is the pretraining burst; its convs start orthogonal (``conv_init``, the cpu
size's), and ``--conv-init torch`` restarts them at torch's default init (TD-MPC2's).

Measured on every 5th buffer frame, encoder in eval mode, unshifted (``shift_in_eval=False``
whatever the run's config; see ``with_measured_encoder``): the latent's spread
(mean per-dim std across frames; a latent that ignores its input has ~0), its effective
rank, the conv features' spread, and the held-out R^2 of a ridge probe from the latent of
each next frame to its reward. Rows go to ``results/pixel_representation.json`` and ``.md``.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import torch
from omegaconf import DictConfig, OmegaConf
from tensordict import TensorDictBase

from benchmarks.results_file import merge_row, write_table
from tcwm_rl.data import make_replay_buffer, read_buffer
from tcwm_rl.diagnostics import effective_rank, latent_spread, linear_probe_r2
from tcwm_rl.envs import get_max_episode_steps, make_env
from tcwm_rl.loops import TDMPCUpdater, load_checkpoint
from tcwm_rl.modules import ConvEncoder
from tcwm_rl.recipes.tdmpc import auto, build_updater, tdmpc_discount

ROOT = Path(__file__).resolve().parent.parent
RESULTS = ROOT / "benchmarks" / "results"


def load_run(run_dir: Path, extra: list[str]) -> tuple[DictConfig, dict]:
    """The run's config (with ``extra`` ``key=value`` overrides) and its newest checkpoint's
    state (``buffer``: the replay buffer's steps, oldest first)."""
    cfg = OmegaConf.load(run_dir / "config.yaml")
    if cfg.obs != "pixels":
        raise ValueError(
            f"--run: '{run_dir}' is a run with obs={cfg.obs}; this probe needs pixels."
        )
    cfg = with_measured_encoder(cfg)
    OmegaConf.set_struct(cfg, True)  # an unknown --extra key raises, naming it
    cfg = OmegaConf.merge(cfg, OmegaConf.from_dotlist(extra))
    state = load_checkpoint(run_dir, {"recipe": "tdmpc"})
    state["buffer"] = read_buffer(state.pop("replay_buffer"))
    return cfg, state


def with_measured_encoder(cfg: DictConfig) -> DictConfig:
    """``cfg`` with the pixel encoder options this probe measured with: the encoder in eval
    mode unshifted (``shift_in_eval=False``), a fresh model's convs orthogonal (``--conv-init
    torch`` restarts them afterwards), and a shift of 4: the runs in
    results/pixel_representation.md predate the options and shifted by 4."""
    options = {"shift_pad": 4, "shift_in_eval": False, "conv_init": "orthogonal"}
    return OmegaConf.merge(cfg, {"model": options})


def make_updater(cfg: DictConfig, buffer_data: TensorDictBase) -> TDMPCUpdater:
    episode_length = get_max_episode_steps(make_env(cfg.env, action_repeat=cfg.action_repeat))
    discount = auto(cfg.loss.discount, tdmpc_discount(episode_length))
    obs_shape = buffer_data["pixels"].shape[1:]
    return build_updater(cfg, obs_shape, buffer_data["action"].shape[-1], discount)


def measure(encoder: ConvEncoder, frames: torch.Tensor, rewards: torch.Tensor) -> dict:
    mode = encoder.training
    encoder.eval()
    with torch.no_grad():
        features = encoder.conv_features(frames)
        latent = encoder.simnorm(encoder.project(features))  # encoder(frames), convs run once
    encoder.train(mode)
    return {
        "latent_spread": float(latent_spread(latent)),
        "effective_rank": float(effective_rank(latent)),
        "conv_spread": float(latent_spread(features)),
        "reward_probe_r2": linear_probe_r2(latent, rewards),
    }


def probe(args: argparse.Namespace) -> dict:
    cfg, state = load_run(args.run, args.extra)
    data = state["buffer"]
    every = torch.arange(0, data.shape[0], 5)
    frames, rewards = data["next", "pixels"][every], data["next", "reward"][every].squeeze(-1)
    torch.manual_seed(args.seed)
    updater = make_updater(cfg, data)
    encoder = updater.loss.world_model.encoder.module
    if not args.train:
        updater.loss.load_state_dict(state["updater"]["loss"])
    if args.conv_init == "torch":
        for conv in encoder.convs:
            if isinstance(conv, torch.nn.Conv2d):
                conv.reset_parameters()
    curve = [{"update": 0, **measure(encoder, frames, rewards)}]
    print(curve[-1], flush=True)
    if args.train:
        buffer = make_replay_buffer(data.shape[0], cfg.planner.horizon, cfg.batch_size)
        buffer.extend(data)
        start = time.perf_counter()
        for update in range(1, args.train + 1):
            metrics = updater.step(buffer.sample())
            if update % args.every == 0 or update == args.train:
                curve.append(
                    {
                        "update": update,
                        **measure(encoder, frames, rewards),
                        "consistency": float(metrics["consistency"]),
                        "reward_ce": float(metrics["reward_ce"]),
                        "seconds": time.perf_counter() - start,
                    }
                )
                print(curve[-1], flush=True)
    return {
        "run": str(args.run.relative_to(ROOT) if args.run.is_relative_to(ROOT) else args.run),
        "env_steps": state["loop"]["agent_steps"] * cfg.action_repeat,
        "mode": f"train {args.train}" if args.train else "checkpoint",
        "conv_init": args.conv_init if args.train else "-",
        "extra": " ".join(args.extra),
        "seed": args.seed,
        "frames": len(frames),
        "curve": curve,
        "label": args.label,
    }


def table(rows: list[dict]) -> str:
    lines = [
        "| run | buffer (env steps) | encoder | conv init | overrides | update | latent spread "
        "| effective rank | conv spread | reward probe R^2 | label |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for row in rows:
        for point in row["curve"]:
            lines.append(
                f"| {row['run']} | {row['env_steps']} | {row['mode']} | {row['conv_init']} "
                f"| {row['extra'] or '-'} | {point['update']} | {point['latent_spread']:.2e} "
                f"| {point['effective_rank']:.1f} | {point['conv_spread']:.2e} "
                f"| {point['reward_probe_r2']:.2f} | {row['label']} |"
            )
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--run", type=Path, required=True, help="a TD-MPC2 pixel run folder")
    parser.add_argument("--train", type=int, default=0, help="updates of a fresh model (0: none)")
    parser.add_argument("--every", type=int, default=200, help="measure every this many updates")
    parser.add_argument("--conv-init", choices=["orthogonal", "torch"], default="orthogonal")
    parser.add_argument("--extra", nargs="*", default=[], help="config overrides, key=value")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--label", default="", help="a few words on the rows")
    parser.add_argument("--results", type=Path, default=RESULTS / "pixel_representation.json")
    parser.add_argument("--threads", type=int, default=1)
    args = parser.parse_args(argv)
    if args.train < 0 or args.every < 1:
        parser.error(f"--train must be >= 0 and --every >= 1, got {args.train} and {args.every}")
    if args.conv_init == "torch" and not args.train:
        parser.error("--conv-init torch restarts the convs: it needs --train N")
    torch.set_num_threads(args.threads)
    torch.set_flush_denormal(True)
    row = probe(args)

    def same(r: dict) -> bool:
        keys = ("run", "env_steps", "mode", "conv_init", "extra", "seed")
        return all(r.get(k) == row[k] for k in keys)

    payload = merge_row(args.results, row, same)
    title = "Pixel representation probe"
    print(write_table(args.results, title, payload, table(payload["runs"])))


if __name__ == "__main__":
    main()
