"""LeWM recipe: a goal-conditioned JEPA world model trained offline from pixel/action
trajectories (next-embedding MSE + SIGReg), then goal-image planning with CEM.

    python recipes/lewm.py                                   # TwoRoom, CPU scale
    python recipes/lewm.py env=tworoom train.steps=3000 seed=2
    python recipes/lewm.py model=paper device=cuda dataset.path=DIR

Every setting is in configs/lewm/ (see configs/lewm/config.yaml). The dataset folder is
collected first when it does not hold a complete dataset (``recipes/collect.py`` does the
same step alone). Writes config.yaml, CSV metrics, checkpoint.pt, eval.json, a summary
figure and episode videos to the output folder.
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

import torch
from omegaconf import DictConfig

from tcwm_rl.config import compose_config
from tcwm_rl.data import make_window_buffer
from tcwm_rl.goal_recipe import (
    build_world_model,
    evaluate_and_report,
    make_offline_loop,
    prepare_dataset,
    run_output_dir,
    start_run,
)
from tcwm_rl.loops import recalibrate_batchnorm
from tcwm_rl.objectives import JEPALoss, SIGReg

CONFIG_DIR = Path(__file__).resolve().parent.parent / "configs" / "lewm"


def run(cfg: DictConfig) -> dict:
    out = run_output_dir(cfg)
    device, loop_config = start_run(cfg, out)
    start = time.perf_counter()
    dataset = prepare_dataset(cfg)
    dataset_s = time.perf_counter() - start
    train_eps, _ = dataset.split(cfg.dataset.holdout)
    world_model = build_world_model(cfg, dataset).to(device)
    loss = JEPALoss(
        world_model,
        sigreg_weight=cfg.loss.sigreg_weight,
        sigreg=SIGReg(cfg.loss.num_projections, cfg.loss.num_knots),
        rollout_weight=cfg.loss.rollout_weight,
    )
    optimizer = torch.optim.AdamW(loss.parameters(), **cfg.optim)
    buffer = make_window_buffer(dataset.rows_of(train_eps), cfg.model.history + 1, cfg.batch_size)
    loop = make_offline_loop(cfg, loop_config, loss, optimizer, buffer, out, device)
    start = time.perf_counter()
    last = loop.run(resume=cfg.resume)
    recalibrate_batchnorm(
        world_model.encoder.module, dataset.rows_of(train_eps)["pixels"].to(device)
    )
    loop.save()  # the recalibrated statistics are what evaluate.py loads
    train_s = time.perf_counter() - start

    seconds = {"dataset": dataset_s, "train": train_s}
    return evaluate_and_report(cfg, world_model, dataset, loop, last, out, seconds)


def main(argv: list[str] | None = None) -> None:
    run(compose_config(CONFIG_DIR, "config", sys.argv[1:] if argv is None else argv))


if __name__ == "__main__":
    main()
