"""``tcwm-diagnose``'s env checks of a TD-MPC run in a dm_control env: the run's planner acts
for some steps, and the simulator states it visits are kept. From those states the env is reset
(its physics set to each state) for counterfactual interventions and the planner's exploitation
gap, scored with the run's own ``RewardValueCost``. The replay buffer keeps no simulator state,
so these states are visited anew."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import torch
from omegaconf import DictConfig, OmegaConf
from tensordict import TensorDict
from torchrl.envs import EnvBase
from torchrl.envs.utils import ExplorationType, set_exploration_type, step_mdp

from tcwm_rl.diagnostics.exploitation import PLAN_SEED, ExploitationGap, exploitation_gap
from tcwm_rl.diagnostics.interventions import InterventionError, intervention_error
from tcwm_rl.diagnostics.report import EnvChecks, timed
from tcwm_rl.loops import OnlineLoop
from tcwm_rl.models import LatentWorldModel
from tcwm_rl.modules import DynamicsEnsemble
from tcwm_rl.planners import LatentMPC

FIRST_SEED = 20_000  # the visited episodes' seeds count up from it


def sim_physics(env: EnvBase) -> Any | None:
    """The dm_control physics under a TorchRL env (its base env's), or None for another env."""
    base = getattr(env, "base_env", env)
    return getattr(getattr(base, "_env", None), "physics", None)


def reset_to(env: EnvBase, seed: int, state: torch.Tensor) -> None:
    """Start the episode of ``seed`` (the task's own draws at reset, such as reacher's target,
    as they were) and set ``env``'s physics to ``state`` (``physics.get_state()``)."""
    env.set_seed(seed)
    env.reset()
    physics = sim_physics(env)
    with physics.reset_context():
        physics.set_state(state.double().numpy())


@dataclass
class Visited:
    """The states the run's planner visited: observations ``[P, O]``, their physics states
    ``[P, S]``, the actions it took there ``[P, A]`` and their episodes' seeds ``[P]``."""

    observations: torch.Tensor
    states: torch.Tensor
    actions: torch.Tensor
    seeds: list[int]


@torch.no_grad()
def visit(env: EnvBase, planner: LatentMPC, key: str, steps: int) -> Visited:
    """``steps`` steps of ``planner`` acting deterministically in ``env`` (episodes seeded
    ``FIRST_SEED``, ``FIRST_SEED + 1``, ... as they end), each step's observation, physics
    state, action and episode seed."""
    physics = sim_physics(env)
    rows: list[tuple[torch.Tensor, torch.Tensor, torch.Tensor]] = []
    seeds: list[int] = []
    seed = FIRST_SEED
    planner.reset()
    env.set_seed(seed)
    td = env.reset()
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        while len(rows) < steps:
            state = torch.as_tensor(physics.get_state().copy())
            td = planner(td)
            rows.append((td.get(key).float().clone(), state, td.get("action").clone()))
            seeds.append(seed)
            td = env.step(td)
            if bool(td.get(("next", "done")).any()):
                seed += 1
                planner.reset()
                env.set_seed(seed)
                td = env.reset()
            else:
                td = step_mdp(td)
    observations, states, actions = (torch.stack(parts) for parts in zip(*rows, strict=True))
    return Visited(observations, states, actions, seeds)


def outcome(
    env: EnvBase, seed: int, state: torch.Tensor, actions: torch.Tensor, key: str
) -> torch.Tensor:
    """Reset ``env`` to ``state`` of the episode of ``seed`` and take ``actions`` ``[H, A]``;
    the observations after each ``[H, O]``."""
    reset_to(env, seed, state)
    seen = []
    for action in actions:
        td = env.step(TensorDict({"action": action}, batch_size=[]))
        seen.append(td.get(("next", key)).float())
    return torch.stack(seen)


def random_actions(
    env: EnvBase, shape: tuple[int, ...], generator: torch.Generator
) -> torch.Tensor:
    """Actions uniform within the env's bounds, ``[*shape, A]``."""
    spec = env.action_spec
    low, high = spec.space.low.float(), spec.space.high.float()
    return low + (high - low) * torch.rand(*shape, low.shape[-1], generator=generator)


@torch.no_grad()
def interventions(
    env: EnvBase,
    world_model: LatentWorldModel,
    visited: Visited,
    key: str,
    scale: float,
    probes: int = 64,
) -> InterventionError:
    """From ``probes`` visited states, the planner's own action and a uniformly random one
    executed in the env reset to the state, their encoded outcomes against the model's
    one-step predictions, normalised by ``scale`` (the diagnosed data's random-pair distance,
    as the report's rollout error)."""
    generator = torch.Generator().manual_seed(0)
    rows = torch.randperm(len(visited.states), generator=generator)[:probes]
    logged = visited.actions[rows]
    random = random_actions(env, (len(rows),), generator)
    outcomes = [
        world_model.encode_obs(
            torch.stack(
                [
                    outcome(env, visited.seeds[r], visited.states[r], a[None], key)[0]
                    for r, a in zip(rows, acts, strict=True)
                ]
            )
        )
        for acts in (logged, random)
    ]
    latents = world_model.encode_obs(visited.observations)
    return intervention_error(
        world_model,
        latents[rows][:, None],
        logged[:, None][:, :0],
        logged,
        random,
        *outcomes,
        scale,
    )


@torch.no_grad()
def exploitation(
    env: EnvBase,
    world_model: LatentWorldModel,
    planner: LatentMPC,
    cost: torch.nn.Module,
    visited: Visited,
    key: str,
    count: int = 50,
) -> ExploitationGap:
    """From ``count`` visited states, the plan ``planner`` picks and a random plan, each
    executed open loop; their ``cost`` (the run's plain ``RewardValueCost``) on the encoded real
    path against on the model's rollout of the plan."""
    generator = torch.Generator().manual_seed(1)
    torch.manual_seed(PLAN_SEED)  # every planner compared plans on the same noise
    rows = torch.randperm(len(visited.states), generator=generator)[:count]
    paths: dict[str, list] = {"planned": [], "random": []}
    for r in rows:
        planner.reset()
        planner(TensorDict({key: visited.observations[r][None]}, batch_size=[1]))
        plan = planner.warm_start_mean[0]  # [H, A]
        for name, actions in (
            ("planned", plan),
            ("random", random_actions(env, plan.shape[:1], generator)),
        ):
            seen = torch.cat(
                [
                    visited.observations[r][None],
                    outcome(env, visited.seeds[r], visited.states[r], actions, key),
                ]
            )
            real = world_model.encode_obs(seen)  # [H + 1, Z]
            imagined = world_model.rollout(real[:1], actions[None])[0]
            paths[name].append((imagined, real, actions))
    stacked = {k: tuple(torch.stack(p) for p in zip(*v, strict=True)) for k, v in paths.items()}
    context = TensorDict({}, batch_size=[len(rows)])
    return exploitation_gap(cost, context, stacked["planned"], stacked["random"])


def online_env_checks(
    cfg: DictConfig,
    loop: OnlineLoop,
    key: str,
    agent_steps: int,
    scale: float,
    penalty: float,
    tasks: int,
) -> EnvChecks | str:
    """The env checks of a TD-MPC run whose env is dm_control's (``loop``'s models loaded at
    ``agent_steps``; ``scale`` the intervention errors' normaliser), or why they are
    skipped."""
    from tcwm_rl.recipes import tdmpc

    env = loop.eval_env
    if sim_physics(env) is None:
        return "skipped: the run's env is not dm_control's, whose physics this resets to a state"
    world_model = loop.updater.loss.world_model
    discount = loop.updater.loss.discount

    def planner_with(weight: float) -> LatentMPC:
        planning = OmegaConf.merge(cfg, {"uncertainty_penalty": weight})
        planner = tdmpc.build_planner(planning, world_model, env.action_spec.shape[-1], discount)
        planner.set_search(**tdmpc.planner_schedule(cfg).settings(agent_steps))
        return planner

    plain, seconds = planner_with(0.0), {}
    with timed(seconds, "visits"):
        visited = visit(env, plain, key, max(tasks, 64) * 2)
    cost = tdmpc.build_cost(
        OmegaConf.merge(cfg, {"uncertainty_penalty": 0.0}), world_model, discount
    )
    with timed(seconds, "interventions"):
        probes = interventions(env, world_model, visited, key, scale)
    with timed(seconds, "exploitation gap"):
        gap = exploitation(env, world_model, plain, cost, visited, key, tasks)
    penalised: tuple[float, ExploitationGap] | str = "skipped: the dynamics is no ensemble"
    if isinstance(world_model.dynamics.module, DynamicsEnsemble):
        with timed(seconds, "penalised gap"):
            gap_p = exploitation(env, world_model, planner_with(penalty), cost, visited, key, tasks)
        penalised = (penalty, gap_p)
    memory = "skipped: a Markov model plans from the current frame"
    return EnvChecks(probes, gap, penalised, memory, seconds)
