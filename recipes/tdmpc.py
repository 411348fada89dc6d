"""`python recipes/tdmpc.py ...` is `tcwm-tdmpc ...`: see tcwm_rl/recipes/tdmpc.py."""

from tcwm_rl.recipes.tdmpc import main

if __name__ == "__main__":
    main()
