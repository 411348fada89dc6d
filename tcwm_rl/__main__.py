"""``python -m tcwm_rl <recipe> [args]``: the same as ``tcwm-<recipe> [args]``."""

import importlib
import sys

from tcwm_rl.recipes import RECIPES


def main() -> None:
    if len(sys.argv) < 2 or sys.argv[1] not in RECIPES:
        sys.exit(f"usage: python -m tcwm_rl {{{'|'.join(RECIPES)}}} [key=value ...] [--help]")
    importlib.import_module(f"tcwm_rl.recipes.{sys.argv[1]}").main(sys.argv[2:])


if __name__ == "__main__":
    main()
