"""`python recipes/tcwm.py ...` is `tcwm-tcwm ...`: see tcwm_rl/recipes/tcwm.py."""

from tcwm_rl.recipes.tcwm import main

if __name__ == "__main__":
    main()
