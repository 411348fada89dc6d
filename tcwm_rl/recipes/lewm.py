"""LeWM recipe: a goal-conditioned JEPA world model trained offline from pixel/action
trajectories (next-embedding MSE + SIGReg), then goal-image planning with CEM.

    tcwm-lewm                                   # TwoRoom, CPU scale
    tcwm-lewm env=tworoom train.steps=3000 seed=2
    tcwm-lewm model=paper device=cuda dataset.path=DIR

Every setting is in ``tcwm_rl/configs/lewm/`` (``--help`` lists them). The dataset folder is
collected first when it does not hold a complete dataset (``recipes/collect.py`` does the
same step alone). Writes config.yaml, CSV metrics, the checkpoint (checkpoint-<n>/), eval.json, a summary
figure and episode videos to the output folder.
"""

from __future__ import annotations

import time
from pathlib import Path

import torch
from omegaconf import DictConfig

from tcwm_rl.data import make_window_buffer
from tcwm_rl.loops import recalibrate_batchnorm
from tcwm_rl.objectives import JEPALoss, SIGReg
from tcwm_rl.recipes.config import check_run_folder, config_dir, hydra_app
from tcwm_rl.recipes.goal import (
    action_normalizer,
    build_world_model,
    evaluate_and_report,
    make_offline_loop,
    prepare_dataset,
    start_run,
)

CONFIG_DIR = config_dir("lewm")


def run(cfg: DictConfig) -> dict:
    out = Path(cfg.output_dir)
    device, loop_config = start_run(cfg)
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
    normalizer = action_normalizer(cfg, dataset)  # None: raw actions
    buffer = make_window_buffer(
        dataset.rows_of(train_eps), cfg.model.history + 1, cfg.batch_size, normalizer
    )
    loop = make_offline_loop(
        cfg, loop_config, loss, optimizer, buffer, out, device, normalizer, dataset.meta
    )
    start = time.perf_counter()
    last = loop.run(resume=cfg.resume)
    recalibrate_batchnorm(
        world_model.encoder.module, dataset.rows_of(train_eps)["pixels"].to(device)
    )
    loop.save()  # the recalibrated statistics are what evaluate.py loads
    train_s = time.perf_counter() - start

    seconds = {"dataset": dataset_s, "train": train_s}
    return evaluate_and_report(cfg, world_model, dataset, loop, last, out, seconds)


main = hydra_app("lewm", run, check=check_run_folder)


if __name__ == "__main__":
    main()
