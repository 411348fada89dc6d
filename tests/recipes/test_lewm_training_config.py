"""The training settings of the goal recipes' configs: model=paper is LeWM's
scripts/train/config/lewm.yaml, the CPU scale and TC-WM keep their measured settings."""

from types import SimpleNamespace

import pytest

from tcwm_rl.recipes.config import compose_config
from tcwm_rl.recipes.goal import offline_loop_config


def test_lewm_paper_trains_with_the_references_settings():
    cfg = compose_config("lewm", overrides=["model=paper"])
    # lewm.yaml: optimizer, loader.batch_size, trainer (max_epochs, precision,
    # gradient_clip_val), loss.sigreg; lewm.py: the warm-up of 1% of the batches
    assert dict(cfg.optim) == {"lr": 5e-5, "weight_decay": 1e-3} and cfg.batch_size == 128
    assert (cfg.loss.sigreg_weight, cfg.loss.num_projections, cfg.loss.num_knots) == (
        0.09,
        1024,
        17,
    )
    loop = offline_loop_config(cfg)
    assert (loop.steps, loop.epochs, loop.precision, loop.grad_clip) == (None, 100, "bf16", 1.0)
    assert (loop.lr_schedule, loop.warmup_steps, loop.warmup_fraction) == ("warmup_cosine", 0, 0.01)
    assert loop.schedule_interval == "step"
    # an epoch counts LeWM's clips, one starting at every env step of frame skip 5
    assert cfg.dataset.frame_skip == 5 and loop.window_offsets == 5
    distinct = compose_config("lewm", overrides=["model=paper", "train.epoch_unit=model_steps"])
    assert offline_loop_config(distinct).window_offsets == 1
    # auto: a dataset imported with every block phase already holds a row per env step
    imported = SimpleNamespace(extra={"import": {"every_phase": True}})
    assert offline_loop_config(cfg, imported).window_offsets == 1
    aligned = SimpleNamespace(extra={"import": {"every_phase": False}})
    assert offline_loop_config(cfg, aligned).window_offsets == 5
    wrong = compose_config("lewm", overrides=["model=paper", "train.epoch_unit=clips"])
    with pytest.raises(ValueError, match=r"train\.epoch_unit.*'auto', 'env_steps'.*'clips'"):
        offline_loop_config(wrong)


def test_lewm_cpu_and_tcwm_keep_their_measured_training_settings():
    cpu = offline_loop_config(compose_config("lewm", overrides=["env=reacher"]))
    assert (cpu.steps, cpu.epochs, cpu.lr_schedule, cpu.precision) == (
        3000,
        None,
        "constant",
        "fp32",
    )
    tworoom = offline_loop_config(compose_config("lewm"))
    assert (tworoom.steps, tworoom.lr_schedule, tworoom.warmup_steps) == (6000, "cosine", 100)
    assert compose_config("lewm").loss.sigreg_weight == 0.1
    for overrides in ([], ["model=paper"]):
        tcwm = offline_loop_config(compose_config("tcwm", overrides=overrides))
        assert (tcwm.epochs, tcwm.lr_schedule, tcwm.precision) == (None, "constant", "fp32")
        assert tcwm.steps == (20000 if overrides else 1500)


def test_steps_on_top_of_the_papers_epochs_is_refused_at_start():
    cfg = compose_config("lewm", overrides=["model=paper", "train.steps=10"])
    with pytest.raises(ValueError, match=r"exactly one of train\.steps.*train\.epochs=null"):
        offline_loop_config(cfg)
    cfg = compose_config("lewm", overrides=["model=paper", "train.steps=10", "train.epochs=null"])
    assert offline_loop_config(cfg).total_steps == 10
