"""`python recipes/collect.py ...` is `tcwm-collect ...`: see tcwm_rl/recipes/collect.py."""

from tcwm_rl.recipes.collect import main

if __name__ == "__main__":
    main()
