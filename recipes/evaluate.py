"""`python recipes/evaluate.py ...` is `tcwm-evaluate ...`: see tcwm_rl/recipes/evaluate.py."""

from tcwm_rl.recipes.evaluate import main

if __name__ == "__main__":
    main()
