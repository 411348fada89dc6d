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

from tcwm_rl.convert import from_lewm, lewm_model_size, load_lewm_checkpoint
from tcwm_rl.data import OfflineDataset, make_window_buffer
from tcwm_rl.loops import recalibrate_batchnorm
from tcwm_rl.loops.distributed import main_first, shard_episodes
from tcwm_rl.models import LatentWorldModel
from tcwm_rl.objectives import JEPALoss, SIGReg
from tcwm_rl.recipes.config import ConfigError, check_run_folder, config_dir, hydra_app
from tcwm_rl.recipes.goal import (
    action_normalizer,
    block_dim,
    build_world_model,
    evaluate_and_report,
    evaluate_planner,
    finished_report,
    make_offline_loop,
    prepare_dataset,
    rows_on_device,
    start_run,
)

CONFIG_DIR = config_dir("lewm")


def check(cfg: DictConfig) -> None:
    """Check what must hold before anything is written.

    ``eval_only=true`` goes with a reference ``checkpoint=`` (a run of ours is re-evaluated by
    tcwm-evaluate), then ``check_run_folder``.

    Args:
        cfg: the run's config.

    Raises:
        ConfigError: if ``eval_only=true`` comes without ``checkpoint=``.
        FileNotFoundError: as ``check_run_folder``.
        ValueError: as ``check_run_folder``.
    """
    if cfg.get("eval_only") and cfg.get("checkpoint") is None:
        raise ConfigError(
            "eval_only=true evaluates a checkpoint the reference saved: give checkpoint=PATH "
            "(a run of ours is re-evaluated with tcwm-evaluate run=DIR)."
        )
    check_run_folder(cfg)


def build_loss(cfg: DictConfig, world_model: LatentWorldModel) -> JEPALoss:
    """LeWM's loss of ``cfg.loss``: next-embedding MSE plus weighted SIGReg."""
    return JEPALoss(
        world_model,
        sigreg_weight=cfg.loss.sigreg_weight,
        sigreg=SIGReg(cfg.loss.num_projections, cfg.loss.num_knots),
        rollout_weight=cfg.loss.rollout_weight,
    )


def run(cfg: DictConfig) -> dict:
    check(cfg)
    out = Path(cfg.output_dir)
    device, loop_config, ranks = start_run(cfg)
    start = time.perf_counter()
    with main_first(ranks):  # collected once, by rank 0
        dataset = prepare_dataset(cfg)
    dataset_s = time.perf_counter() - start
    if cfg.get("eval_only"):  # check_run_folder: with a reference checkpoint
        return evaluate_reference_checkpoint(cfg, dataset, out, device)
    train_eps, _ = dataset.split(cfg.dataset.holdout)
    world_model = build_world_model(cfg, dataset).to(device)
    loss = build_loss(cfg, world_model)
    optimizer = torch.optim.AdamW(loss.parameters(), **cfg.optim)
    normalizer = action_normalizer(cfg, dataset)  # None: raw actions
    rows = dataset.rows_of(shard_episodes(train_eps, ranks))
    rows = rows_on_device(rows, device, cfg.dataset.get("on_device", "auto"))
    buffer = make_window_buffer(rows, cfg.model.history + 1, cfg.batch_size, normalizer)
    loop = make_offline_loop(
        cfg, loop_config, loss, optimizer, buffer, out, device, normalizer, dataset.meta, ranks
    )
    start = time.perf_counter()
    last = loop.run(resume=cfg.resume)
    if not loop.end_distributed():  # the other ranks are done: rank 0 evaluates
        return {"rank": ranks.rank, "train_updates": loop.num_updates}
    if (report := finished_report(loop, out)) is not None:
        return report
    recalibrate_batchnorm(
        world_model.encoder.module, dataset.rows_of(train_eps)["pixels"].to(device)
    )
    loop.save()  # the recalibrated statistics are what evaluate.py loads
    train_s = time.perf_counter() - start

    seconds = {"dataset": dataset_s, "train": train_s}
    return evaluate_and_report(cfg, world_model, dataset, loop, last, out, seconds)


def evaluate_reference_checkpoint(
    cfg: DictConfig, dataset: OfflineDataset, out: Path, device: torch.device
) -> dict:
    """Evaluate a LeWM saved by the reference (``checkpoint=PATH``); nothing is trained.

    The checkpoint (stable-worldmodel's ``save_pretrained``: a weights ``.pt``, or its folder
    with the ``config.json``) is converted by ``tcwm_rl.convert.from_lewm`` and evaluated with
    the config's planner and protocol on tasks of ``dataset``. Writes eval.json, summary.png and
    videos to ``out``.

    Args:
        cfg: the run's config, with ``checkpoint=PATH``.
        dataset: the dataset of the tasks; it also gives the action statistics the model plans
            with, under ``dataset.normalize_actions``.
        out: the folder the outputs are written to.
        device: the device the world model runs on.

    Returns:
        The evaluation report.

    Raises:
        ConfigError: if the checkpoint's action blocks or frame size do not match the dataset's
            or ``model.image_size``.
    """
    state_dict, config = load_lewm_checkpoint(cfg.checkpoint)
    size, block = lewm_model_size(state_dict, config)
    if block != block_dim(dataset):
        raise ConfigError(
            f"checkpoint {cfg.checkpoint}: its action blocks have {block} values; the dataset's "
            f"have {block_dim(dataset)} (action_dim {dataset.meta.action_dim} x frame_skip "
            f"{dataset.meta.frame_skip}): use the env and dataset.frame_skip it was trained on."
        )
    if size.image_size != cfg.model.image_size:
        raise ConfigError(
            f"checkpoint {cfg.checkpoint}: its encoder takes {size.image_size} px frames; "
            f"model.image_size is {cfg.model.image_size}: set model.image_size={size.image_size} "
            "(and a dataset of that size)."
        )
    world_model = from_lewm(state_dict, config=config).to(device)
    out.mkdir(parents=True, exist_ok=True)
    report = evaluate_planner(
        cfg, world_model, dataset, out, action_normalizer=action_normalizer(cfg, dataset)
    )
    planned, random = report["planner"], report["random"]
    print(
        f"[lewm] {cfg.env}: reference checkpoint {cfg.checkpoint}: success "
        f"{planned['success_rate']:.0%} over {planned['episodes']} episodes "
        f"(random policy {random['success_rate']:.0%})"
    )
    return report


main = hydra_app("lewm", run, check=check)


if __name__ == "__main__":
    main()
