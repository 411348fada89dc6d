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

import json
import sys
import time
from pathlib import Path

import torch
from omegaconf import DictConfig, OmegaConf

from tcwm_rl.config import compose_config, resolve_device
from tcwm_rl.data import make_window_buffer
from tcwm_rl.goal_recipe import build_world_model, evaluate_planner, prepare_dataset
from tcwm_rl.loops import OfflineLoop, OfflineLoopConfig, make_logger, recalibrate_batchnorm
from tcwm_rl.objectives import JEPALoss, SIGReg

CONFIG_DIR = Path(__file__).resolve().parent.parent / "configs" / "lewm"


def output_dir(cfg: DictConfig) -> Path:
    if cfg.output_dir is not None:
        return Path(cfg.output_dir)
    return Path("runs") / "lewm" / f"{cfg.env}-{cfg.model.name}-s{cfg.seed}"


def run(cfg: DictConfig) -> dict:
    torch.manual_seed(cfg.seed)
    torch.set_num_threads(cfg.num_threads)
    device = resolve_device(cfg.device)
    out = output_dir(cfg)
    if cfg.resume and not (out / "checkpoint.pt").is_file():
        raise FileNotFoundError(
            f"resume=true but '{out / 'checkpoint.pt'}' does not exist; run without resume or "
            "set output_dir to the folder of the run to continue."
        )
    start = time.perf_counter()
    dataset = prepare_dataset(cfg)
    dataset_s = time.perf_counter() - start
    train_eps, _ = dataset.split(cfg.dataset.holdout)
    world_model = build_world_model(cfg, dataset).to(device)
    loss = JEPALoss(
        world_model,
        sigreg_weight=cfg.loss.sigreg_weight,
        sigreg=SIGReg(cfg.loss.num_projections, cfg.loss.num_knots),
    )
    optimizer = torch.optim.AdamW(loss.parameters(), **cfg.optim)
    out.mkdir(parents=True, exist_ok=True)
    if not cfg.resume:
        (out / "config.yaml").write_text(OmegaConf.to_yaml(cfg))
    loop = OfflineLoop(
        loss,
        make_window_buffer(dataset.rows_of(train_eps), cfg.model.history + 1, cfg.batch_size),
        optimizer,
        OfflineLoopConfig(
            steps=cfg.train.steps,
            log_every=cfg.train.log_every,
            checkpoint_every=cfg.train.checkpoint_every,
            grad_clip=cfg.train.grad_clip,
            progress=cfg.progress,
        ),
        out,
        make_logger(cfg.logger.backend, out, "logs", cfg.logger.wandb_mode, cfg.logger.project),
        meta={"recipe": "lewm", "env": cfg.env, "model": cfg.model.name},
        device=device,
    )
    start = time.perf_counter()
    last = loop.run(resume=cfg.resume)
    recalibrate_batchnorm(
        world_model.encoder.module, dataset.rows_of(train_eps)["pixels"].to(device)
    )
    loop.save()  # the recalibrated statistics are what evaluate.py loads
    train_s = time.perf_counter() - start

    report = evaluate_planner(cfg, world_model, dataset, out, loop.history)
    report["train_updates"], report["final_train"] = loop.num_updates, last
    report["dataset_s"], report["train_s"] = round(dataset_s, 1), round(train_s, 1)
    (out / "eval.json").write_text(json.dumps(report, indent=1))
    planner, random = report["planner"], report["random"]
    print(
        f"[lewm] {cfg.env} (model={cfg.model.name}): success "
        f"{100 * planner['success_rate']:.0f}% (95% CI {100 * planner['ci_low']:.0f}-"
        f"{100 * planner['ci_high']:.0f}%) over {planner['episodes']} episodes; random policy "
        f"{100 * random['success_rate']:.0f}%; {1000 * planner['median_plan_s']:.0f} ms per "
        f"plan. Outputs in {out}"
    )
    return report


def main(argv: list[str] | None = None) -> None:
    run(compose_config(CONFIG_DIR, "config", sys.argv[1:] if argv is None else argv))


if __name__ == "__main__":
    main()
