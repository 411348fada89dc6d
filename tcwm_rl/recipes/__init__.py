"""The recipes: hydra programs that wire env, world model, loss, planner, buffer and loop from
a config in ``tcwm_rl/configs/``. Each module has a ``main`` (the console command
``tcwm-<name>``, also ``python -m tcwm_rl.recipes.<name>``) and a ``run(cfg)`` for Python use:

    from tcwm_rl.recipes import tdmpc
    from tcwm_rl.recipes.config import compose_config
    tdmpc.run(compose_config("tdmpc", overrides=["steps=2000"]))
"""

RECIPES = ("tdmpc", "lewm", "tcwm", "collect", "evaluate", "diagnose")
