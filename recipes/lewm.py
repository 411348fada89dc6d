"""`python recipes/lewm.py ...` is `tcwm-lewm ...`: see tcwm_rl/recipes/lewm.py."""

from tcwm_rl.recipes.lewm import main

if __name__ == "__main__":
    main()
