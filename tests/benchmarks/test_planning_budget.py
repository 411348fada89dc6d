"""benchmarks/planning_budget.py evaluates a run's checkpoint at each horizon x iterations and
from its policy prior alone, on the same episodes, and leaves the run as it was."""

import hashlib
import json

import pytest

from tcwm_rl.recipes import tdmpc
from tcwm_rl.recipes.config import compose_config


def _files(folder):
    return {p: hashlib.sha256(p.read_bytes()).hexdigest() for p in folder.rglob("*") if p.is_file()}


@pytest.mark.parametrize("method", ["tdmpc2", "tdmpc"])
def test_planning_budget_rows_figure_and_an_untouched_run(method, tmp_path, tdmpc_tiny):
    from benchmarks import planning_budget

    run, results = tmp_path / "run", tmp_path / "budget.json"
    extra = ["action_repeat=2", "train.frames_per_batch=4"] if method == "tdmpc" else []
    overrides = [*tdmpc_tiny, f"method={method}", *extra, "steps=200", f"output_dir={run}"]
    tdmpc.run(compose_config(tdmpc.CONFIG_DIR, overrides=overrides))
    before = _files(run)
    planning_budget.main(
        [
            str(run),
            "--horizons",
            "1",
            "2",
            "--iterations",
            "1",
            "2",
            "--episodes",
            "1",
            "--results",
            str(results),
        ]  # fmt: skip
    )
    rows = json.loads(results.read_text())["runs"]
    assert [r["setting"] for r in rows] == ["h1 i1", "h1 i2", "h2 i1", "h2 i2", "policy"]
    assert all(r["agent_steps"] == 200 and r["env_steps"] == 400 for r in rows)
    assert all(r["method"] == method and len(r["returns"]) == 1 for r in rows)
    assert len({round(r["mean_return"], 6) for r in rows}) > 1  # the budget changes the plans
    assert results.with_suffix(".png").is_file()
    assert "| policy |" in results.with_suffix(".md").read_text()
    assert _files(run) == before  # no checkpoint, log or eval file written into the run


def test_policy_prior_acts_with_its_mean_when_evaluating(tdmpc_tiny, tmp_path):
    import torch
    from tensordict import TensorDict
    from torchrl.envs.utils import ExplorationType, set_exploration_type

    from tcwm_rl.planners import PolicyPriorActor

    cfg = compose_config(tdmpc.CONFIG_DIR, overrides=[*tdmpc_tiny, f"output_dir={tmp_path}"])
    updater = tdmpc.build_updater(cfg, [3], action_dim=1, discount=0.99)
    actor = PolicyPriorActor(updater.loss.world_model)
    td = TensorDict({"observation": torch.randn(4, 3)}, [4])
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        first, second = actor(td.clone())["action"], actor(td.clone())["action"]
    assert torch.equal(first, second) and first.shape == (4, 1)
    explored = actor(td.clone())["action"]  # collecting: the policy's sample
    assert not torch.equal(explored, first) and explored.abs().max() <= 1
