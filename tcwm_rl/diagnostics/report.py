"""One report of a world model's planning-relevant diagnostics on encoded trajectories: the
numbers (``diagnose``), each with a one-line reading, written as Markdown + JSON with the
rollout-error figure (``write_report``). ``tcwm-diagnose`` (``recipes/diagnose.py``) feeds it a
run's model and data; a user's own ``LatentWorldModel`` goes through ``diagnose`` directly."""

from __future__ import annotations

import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import asdict, dataclass, field
from pathlib import Path

import torch

from tcwm_rl.diagnostics.collapse import latent_spread
from tcwm_rl.diagnostics.exploitation import ExploitationGap, paired_change
from tcwm_rl.diagnostics.interventions import InterventionError
from tcwm_rl.diagnostics.neighbours import neighbour_retrieval
from tcwm_rl.diagnostics.rollouts import (
    action_sensitivity,
    goal_distance_quality,
    history_error,
    proprio_rollout_error,
    rollout_error,
)
from tcwm_rl.diagnostics.uncertainty import disagreement_calibration
from tcwm_rl.models.world_model import LatentWorldModel
from tcwm_rl.modules.ensemble import DynamicsEnsemble
from tcwm_rl.objectives.sigreg import SIGReg
from tcwm_rl.objectives.statistics import effective_rank
from tcwm_rl.utils import write_json_atomic


@dataclass(frozen=True)
class Finding:
    """One diagnostic's number, or why it was skipped.

    Attributes:
        name: the diagnostic.
        value: its number; None when skipped.
        reading: how to read it, or why it was skipped.
    """

    name: str
    value: float | None
    reading: str


NO_ENV = "skipped: no env that resets to a given state"


@dataclass(frozen=True)
class EnvChecks:
    """The diagnostics run in the real env (a goal env reset to dataset states), each its
    result or why it was skipped.

    Attributes:
        interventions: the counterfactual probes' errors (``intervention_error``).
        exploitation: the planner's cost gap against random plans' (``exploitation_gap``).
        penalised: ``(weight, gap)`` of the planner with ``uncertainty_penalty=weight``.
        memory_success: the planner's goal success from the current frame alone and from the
            model's whole window.
        seconds: what each check took, by name (``timed``).
    """

    interventions: InterventionError | str = NO_ENV
    exploitation: ExploitationGap | str = NO_ENV
    penalised: tuple[float, ExploitationGap | str] | str = NO_ENV
    memory_success: tuple[float, float] | str = NO_ENV
    seconds: dict[str, float] = field(default_factory=dict)


@contextmanager
def timed(seconds: dict[str, float], name: str) -> Iterator[None]:
    """Record the wall seconds of the block under ``seconds[name]``."""
    start = time.perf_counter()
    yield
    seconds[name] = round(time.perf_counter() - start, 1)


@dataclass(frozen=True)
class Report:
    """The findings, the rollout error per horizon and the ensemble's reliability bins (for
    the figures; None without an ensemble) and the data's size."""

    findings: list[Finding]
    rollout: dict
    trajectories: int
    steps: int
    calibration_bins: list[tuple[float, float]] | None = None


def diagnose(
    world_model: LatentWorldModel,
    latents: torch.Tensor,
    actions: torch.Tensor,
    horizon: int,
    states: torch.Tensor | None = None,
    proprio: torch.Tensor | None = None,
    env_checks: EnvChecks | None = None,
) -> Report:
    """Every diagnostic that applies to encoded trajectories.

    Args:
        world_model: the model.
        latents: the encoded trajectories ``[N, T, Z]`` (held-out data where there is some).
        actions: their actions ``[N, T, A]``, as the model takes them (normalised if it was
            trained so).
        horizon: the longest open-loop horizon.
        states: their true states ``[N, T, S]`` for the goal-distance and neighbour checks;
            None: skipped.
        proprio: the real proprio ``[N, T, P]`` a ``proprio_head`` (TC-WM) is read against;
            None or a model without the head: skipped.
        env_checks: the diagnostics run in the real env (``EnvChecks``); None: all skipped.

    Returns:
        The report.
    """
    checks = env_checks or EnvChecks()
    interventions, exploitation = checks.interventions, checks.exploitation
    penalised, memory_success = checks.penalised, checks.memory_success
    findings = []
    error = rollout_error(world_model, latents, actions, horizon)
    findings += [
        Finding(
            "rollout error, 1 step (normalised)",
            error.normalized[0],
            "squared latent error over a random pair's: 0 exact, 1 no better than a random "
            "latent of the data",
        ),
        Finding(
            f"rollout error, {horizon} steps (normalised)",
            error.normalized[-1],
            "the same at the longest horizon: how far open-loop plans drift",
        ),
        Finding(
            "rollout error growth per step",
            error.slope,
            "least-squares slope over horizons 1..H: near 0 stable, large compounding",
        ),
    ]
    name = f"proprio head error, {horizon} steps (normalised)"
    if world_model.proprio_head is None or proprio is None:
        why = "the model has no proprio head (TC-WM's)" if proprio is not None else "no proprio"
        findings.append(Finding(name, None, f"skipped: {why}"))
    else:
        errors = proprio_rollout_error(world_model, latents, actions, proprio, horizon)
        findings.append(
            Finding(
                name,
                errors[-1],
                "the proprio head on open-loop rollouts against the real proprio, over its "
                "variance: 0 exact, 1 no better than the mean proprio",
            )
        )
    sensitivity = action_sensitivity(world_model, latents, actions)
    findings.append(
        Finding(
            "action sensitivity",
            sensitivity.ratio,
            "next-latent movement when the action is swapped, over the real next latents' "
            "spread: ~0 the model ignores actions",
        ),
    )
    findings.append(
        Finding(
            "action sensitivity, over a real step",
            sensitivity.per_step,
            "the same movement over how far a real latent moves in one step: ~0 the model "
            "ignores actions, ~2 actions alone drive each step (a velocity-commanded point)",
        )
    )
    flat = latents.reshape(-1, latents.shape[-1])
    rank = float(effective_rank(flat))
    findings += [
        Finding(
            "latent spread",
            float(latent_spread(flat)),
            "mean per-dim std across the data's latents: ~0 collapsed to a point",
        ),
        Finding(
            "effective rank",
            rank,
            f"of the centred latents (their singular values), out of {flat.shape[-1]} dims: 1 "
            "collapsed to a line",
        ),
    ]
    findings += [
        Finding(
            "smallest per-dim std",
            float(flat.float().std(0).min()),
            "the least-used latent dim's std across the data: ~0 a dead dim",
        ),
        Finding(
            "SIGReg statistic",
            float(SIGReg()(flat.float())),
            "sliced Epps-Pulley distance of the latents from N(0, I), LeWM's regulariser: 0 "
            "Gaussian (SimNorm latents, TD-MPC's, are not meant to be)",
        ),
    ]
    if world_model.history == 1:
        findings.append(Finding("memory", None, "skipped: a Markov model (history 1)"))
    else:
        errors = history_error(world_model, latents, actions)
        findings.append(
            Finding(
                "memory",
                errors[0] / max(errors[-1], 1e-12),
                f"one-step error from the current frame alone over from its {len(errors)}-frame "
                f"window ({errors[0]:.3g} / {errors[-1]:.3g}): > 1 the model uses its past",
            )
        )
    if isinstance(memory_success, str):
        findings.append(Finding("memory, planning success", None, memory_success))
    else:
        alone, full = memory_success
        findings.append(
            Finding(
                "memory, planning success",
                full - alone,
                f"goal success from the whole window ({full:.0%}) minus from the current frame "
                f"alone ({alone:.0%}): > 0 planning needs the model's memory",
            )
        )
    if states is None:
        findings += [
            Finding(name, None, "skipped: no true states given")
            for name in ("goal-distance quality", "neighbour retrieval")
        ]
    else:
        findings += [
            Finding(
                "goal-distance quality",
                goal_distance_quality(latents, states),
                "Spearman of latent vs true distance to the trajectory's last state: 1 a goal "
                "cost orders states as true distance does, ~0 unrelated",
            ),
            Finding(
                "neighbour retrieval",
                neighbour_retrieval(latents, states),
                "true-state error of each frame's nearest latent in the other episodes over a "
                "random frame's: ~0 the latent retrieves the same state, 1 no better than chance",
            ),
        ]
    if isinstance(interventions, str):
        findings.append(Finding("intervention error ratio", None, interventions))
    else:
        findings += [
            Finding(
                "intervention error, logged actions (normalised)",
                interventions.logged,
                f"one-step error against the real env's outcome from {interventions.probes} "
                "reset states, under the data's own actions",
            ),
            Finding(
                "intervention error, intervened actions (normalised)",
                interventions.intervened,
                "the same under uniformly random actions the data rarely holds",
            ),
            Finding(
                "intervention error ratio",
                interventions.ratio,
                "intervened over logged: ~1 the model knows actions' effects off the data's "
                "policy, >> 1 only the behaviour policy's",
            ),
        ]
    if isinstance(exploitation, str):
        findings.append(Finding("exploitation gap, planner's plans", None, exploitation))
    else:
        low, high = exploitation.planned_ci
        r_low, r_high = exploitation.random_ci
        findings += [
            Finding(
                "exploitation gap, planner's plans",
                exploitation.planned,
                f"realised minus predicted cost of the plans picked on {exploitation.tasks} "
                f"tasks (95% CI {low:.3g} to {high:.3g}): above random plans' the planner "
                "exploits model error",
            ),
            Finding(
                "exploitation gap, random plans",
                exploitation.random,
                f"the same for random plans from the same starts (95% CI {r_low:.3g} to "
                f"{r_high:.3g})",
            ),
        ]
    name = "exploitation gap, uncertainty-penalised planner"
    if isinstance(penalised, str) or isinstance(penalised[1], str):
        why = penalised if isinstance(penalised, str) else penalised[1]
        findings.append(Finding(name, None, why))
    else:
        weight, gap = penalised
        low, high = gap.planned_ci
        findings.append(
            Finding(
                name,
                gap.planned,
                f"the same with uncertainty_penalty={weight:g} (95% CI {low:.3g} to {high:.3g}): "
                "below the plain planner's the penalty keeps plans where the model is right",
            )
        )
        if not isinstance(exploitation, str) and exploitation.tasks == gap.tasks:
            change, (c_low, c_high) = paired_change(gap.planned_gaps, exploitation.planned_gaps)
            findings.append(
                Finding(
                    "exploitation gap change, penalised minus plain",
                    change,
                    f"per task on the same {gap.tasks} tasks (95% CI {c_low:.3g} to "
                    f"{c_high:.3g}): an interval below 0 is a gap the penalty lowers",
                )
            )
    bins = None
    if not isinstance(world_model.dynamics.module, DynamicsEnsemble):
        findings.append(
            Finding(
                "uncertainty calibration",
                None,
                "skipped: the dynamics is no ensemble (train with model.dynamics_ensemble=K)",
            )
        )
    else:
        calibration = disagreement_calibration(world_model, latents, actions)
        bins = calibration.bins
        findings.append(
            Finding(
                "uncertainty calibration",
                calibration.spearman,
                f"Spearman of the members' disagreement and the mean's one-step error over "
                f"{calibration.steps} steps (Pearson {calibration.pearson:.3g}): 1 the "
                "disagreement marks the wrong predictions, ~0 it says nothing",
            )
        )
    rollout = {"horizons": error.horizons, "normalized": error.normalized, "mse": error.mse}
    return Report(findings, rollout, latents.shape[0], latents.shape[1], bins)


def write_report(
    report: Report, out: Path, title: str, config: str, cost: dict[str, float] | None = None
) -> Path:
    """Write ``report.md`` (summary table, figures, config), ``report.json``,
    ``rollout_error.png`` and, for an ensemble, ``calibration.png`` (its reliability plot)
    into ``out``.

    Args:
        report: the findings.
        out: the folder (created).
        title: the report's heading (the run, its model and data).
        config: the exact config, as YAML.
        cost: what the diagnosis took (``wall_s``, ``peak_rss_mb``), said under the title and
            kept in the JSON; None: not said.

    Returns:
        The Markdown file.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out.mkdir(parents=True, exist_ok=True)
    fig, ax = plt.subplots(figsize=(5, 3.5))
    ax.plot(report.rollout["horizons"], report.rollout["normalized"], marker="o")
    ax.set_xlabel("open-loop horizon (model steps)")
    ax.set_ylabel("latent error / random pair")
    ax.set_ylim(bottom=0)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(out / "rollout_error.png", dpi=100)
    plt.close(fig)
    figures = ["![rollout error](rollout_error.png)"]
    if report.calibration_bins is not None:
        fig, ax = plt.subplots(figsize=(5, 3.5))
        ax.plot(*zip(*report.calibration_bins, strict=True), marker="o")
        ax.set_xlabel("members' disagreement (bin mean)")
        ax.set_ylabel("one-step error (bin mean)")
        ax.grid(alpha=0.3)
        fig.tight_layout()
        fig.savefig(out / "calibration.png", dpi=100)
        plt.close(fig)
        figures.append("![uncertainty calibration](calibration.png)")
    took = ""
    if cost is not None:
        took = (
            f" Diagnosed in {cost['wall_s'] / 60:.1f} min, peak RSS {cost['peak_rss_mb']:.0f} MB."
        )
        if cost.get("stage_s"):
            stages = ", ".join(f"{k} {v / 60:.1f}" for k, v in cost["stage_s"].items())
            took += f" Of which, in min: {stages}."
    rows = [
        f"| {f.name} | {'-' if f.value is None else f'{f.value:.4g}'} | {f.reading} |"
        for f in report.findings
    ]
    text = "\n".join(
        [
            f"# {title}",
            "",
            f"{report.trajectories} trajectories of {report.steps} model steps." + took,
            "",
            "| diagnostic | value | reading |",
            "|---|---|---|",
            *rows,
            "",
            *figures,
            "",
            "## Config",
            "",
            "```yaml",
            config.rstrip(),
            "```",
            "",
        ]
    )
    path = out / "report.md"
    path.write_text(text)
    write_json_atomic(out / "report.json", {**asdict(report), "title": title, **(cost or {})})
    return path
