"""TC-WM recipe: a frozen visual foundation encoder, one learned linear projection to a
compact latent (a proprio-aligned slice z^s and a context slice z^c), a linear decoder of the
frozen embedding and transformer dynamics, planned toward a goal image with the shared CEM.

    tcwm-tcwm                                     # TwoRoom, CPU scale
    tcwm-tcwm model.projection=random             # ablations: random | mlp projection,
    tcwm-tcwm loss.align_coef=0                   #   no alignment,
    tcwm-tcwm loss.rec_coef=0                     #   no reconstruction
    tcwm-tcwm model=paper frozen.weights_path=dinov2_vits14_pretrain.pth device=cuda

Every setting is in ``tcwm_rl/configs/tcwm/`` (``--help`` lists them). The dataset is LeWM's (collected first when its folder
does not hold a complete one); frozen embeddings are computed once per frame and cached
under the dataset folder. Writes config.yaml, CSV metrics, the checkpoint (checkpoint-<n>/), eval.json, a
summary figure and episode videos to the output folder.
"""

from __future__ import annotations

import time
from pathlib import Path

import torch
from omegaconf import DictConfig
from tensordict import TensorDict

from tcwm_rl.data import cache_embeddings, make_window_buffer
from tcwm_rl.loops.distributed import main_first, shard_episodes
from tcwm_rl.objectives import TCWMLoss
from tcwm_rl.recipes.config import check_run_folder, config_dir, hydra_app
from tcwm_rl.recipes.goal import (
    build_frozen_encoder,
    build_world_model,
    dataset_dir,
    evaluate_and_report,
    finished_report,
    make_offline_loop,
    prepare_dataset,
    rows_on_device,
    start_run,
)

CONFIG_DIR = config_dir("tcwm")


def training_rows(dataset, embeddings: torch.Tensor, episodes: torch.Tensor) -> TensorDict:
    """The rows of ``episodes`` with their cached ``embedding`` (flattened) instead of pixels.

    Args:
        dataset: the offline dataset.
        embeddings: the cached frozen embeddings, indexed as the dataset's rows.
        episodes: the episodes whose rows are taken.

    Returns:
        The rows, with ``embedding`` and without ``pixels``.
    """
    index = dataset.row_index(episodes)
    rows = dataset.steps[index].exclude("pixels")
    rows.set("embedding", embeddings[index].reshape(len(index), -1))
    return rows


def make_optimizer(
    loss: TCWMLoss, world_model: torch.nn.Module, optim: DictConfig
) -> torch.optim.Optimizer:
    """AdamW over every trainable parameter, the projection's map at its own learning rate.

    The projection's map is at ``optim.projection_lr`` when set. Adam moves each weight by about
    lr per step, so the latent moves by about lr x the input's L1 norm: a wide patch-grid input
    needs a smaller step than the pooled one.

    Args:
        loss: the loss whose trainable parameters are optimised.
        world_model: the world model whose ``encoder.module.projection.map`` is the projection.
        optim: AdamW's settings plus ``projection_lr`` (None: one group for all parameters).

    Returns:
        The optimizer.
    """
    settings = {k: v for k, v in optim.items() if k != "projection_lr"}
    trainable = [p for p in loss.parameters() if p.requires_grad]
    if optim.get("projection_lr") is None:  # one group, as runs from before the option
        return torch.optim.AdamW(trainable, **settings)
    projection = {id(p) for p in world_model.encoder.module.projection.map.parameters()}
    groups = [
        {"params": [p for p in trainable if id(p) not in projection]},
        {"params": [p for p in trainable if id(p) in projection], "lr": optim.projection_lr},
    ]
    return torch.optim.AdamW([g for g in groups if g["params"]], **settings)


def run(cfg: DictConfig) -> dict:
    out = Path(cfg.output_dir)
    device, loop_config, ranks = start_run(cfg)
    start = time.perf_counter()
    with main_first(ranks):  # collected and embedded once, by rank 0
        dataset = prepare_dataset(cfg)
        frozen = build_frozen_encoder(cfg)
        progress = cfg.progress and ranks.main
        embeddings = cache_embeddings(dataset, frozen, dataset_dir(cfg), progress=progress)
    dataset_s = time.perf_counter() - start
    train_eps, _ = dataset.split(cfg.dataset.holdout)
    world_model = build_world_model(cfg, dataset, frozen).to(device)
    loss = TCWMLoss(world_model, **cfg.loss)
    optimizer = make_optimizer(loss, world_model, cfg.optim)
    rows = training_rows(dataset, embeddings, shard_episodes(train_eps, ranks))
    rows = rows_on_device(rows, device, cfg.dataset.get("on_device", "auto"))
    buffer = make_window_buffer(rows, cfg.model.history + 1, cfg.batch_size)
    loop = make_offline_loop(
        cfg,
        loop_config,
        loss,
        optimizer,
        buffer,
        out,
        device,
        dataset_meta=dataset.meta,
        ranks=ranks,
    )
    start = time.perf_counter()
    last = loop.run(resume=cfg.resume)
    if not loop.end_distributed():  # the other ranks are done: rank 0 evaluates
        return {"rank": ranks.rank, "train_updates": loop.num_updates}
    if (report := finished_report(loop, out)) is not None:
        return report
    train_s = time.perf_counter() - start

    seconds = {"dataset": dataset_s, "train": train_s}
    return evaluate_and_report(cfg, world_model, dataset, loop, last, out, seconds)


main = hydra_app("tcwm", run, check=check_run_folder)


if __name__ == "__main__":
    main()
