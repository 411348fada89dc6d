"""The package's layers (DESIGN.md, "Layers"): no module imports a package above its own,
and the lower packages import without the env suites or matplotlib."""

import ast
import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
PACKAGE = ROOT / "tcwm_rl"
# Top to bottom; a package may import only packages below it (and itself).
ORDER = (
    "recipes",
    "configs",
    "loops",
    "diagnostics",
    "objectives",
    "planners",
    "convert",
    "models",
    "modules",
    "data",
    "envs",
    "utils",
)
# Package data only (config files): imports nothing of tcwm_rl.
DATA_ONLY = ("configs",)
SUITES = ("dm_control", "metaworld", "ogbench", "gym_pusht")
LIGHT_PACKAGES = (
    "tcwm_rl.planners",
    "tcwm_rl.objectives",
    "tcwm_rl.loops",
    "tcwm_rl.data",
    "tcwm_rl.models",
)


def layer_of(module: str, package_dir: Path) -> str | None:
    """The layer of the dotted ``module`` (None outside tcwm_rl): its first sub-package, or
    ``recipes`` for the package root and its top-level modules (config.py, goal_recipe.py)."""
    parts = module.split(".")
    if parts[0] != "tcwm_rl":
        return None
    if len(parts) == 1 or parts[1] in ORDER:
        return "recipes" if len(parts) == 1 else parts[1]
    if (package_dir / parts[1]).is_dir():
        raise AssertionError(f"tcwm_rl/{parts[1]}/ is in no layer; add it to ORDER in {__file__}.")
    return "recipes"


def module_name(path: Path, package_dir: Path) -> str:
    parts = path.relative_to(package_dir.parent).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def imported_modules(path: Path, package_dir: Path) -> list[tuple[int, str]]:
    """(line, dotted module) of every import in ``path``: ``import``/``from`` statements at
    any depth (inside functions and ``TYPE_CHECKING`` blocks too), relative ones resolved,
    and ``import_module("...")`` calls with a literal name."""
    name = module_name(path, package_dir)
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    found = []
    for node in ast.walk(ast.parse(path.read_text(), filename=str(path))):
        if isinstance(node, ast.Import):
            found += [(node.lineno, alias.name) for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                anchor = package.split(".")[: len(package.split(".")) - node.level + 1]
                base = ".".join(anchor + ([node.module] if node.module else []))
            # `from tcwm_rl import data` / `from . import x` import the sub-modules named
            found += [(node.lineno, f"{base}.{alias.name}") for alias in node.names]
        elif (
            isinstance(node, ast.Call)
            and getattr(node.func, "attr", getattr(node.func, "id", None)) == "import_module"
            and node.args
            and isinstance(node.args[0], ast.Constant)
            and isinstance(node.args[0].value, str)
        ):
            found.append((node.lineno, node.args[0].value))
    return found


def layer_violations(package_dir: Path) -> list[str]:
    """One line per import of a package above the importing module's own layer."""
    rank = {layer: i for i, layer in enumerate(ORDER)}
    violations = []
    for path in sorted(package_dir.rglob("*.py")):
        own = layer_of(module_name(path, package_dir), package_dir)
        for line, target in imported_modules(path, package_dir):
            target_layer = layer_of(target, package_dir)
            if target_layer is None:
                continue
            where = f"{path.relative_to(package_dir.parent)}:{line}"
            if own in DATA_ONLY:
                violations.append(f"{where}: {own} is data only but imports {target}")
            elif rank[target_layer] < rank[own]:
                violations.append(
                    f"{where}: {own} imports {target} ({target_layer}), a layer above {own}"
                )
    return violations


def test_no_module_imports_a_layer_above_its_own():
    violations = layer_violations(PACKAGE)
    assert not violations, "upward imports:\n" + "\n".join(violations)


def test_the_layer_check_catches_upward_imports(tmp_path):
    """The check itself: absolute, relative, in-function and import_module imports upwards
    are reported with file, line and both layers; imports downwards are not."""
    package = tmp_path / "tcwm_rl"
    files = {
        "__init__.py": "",
        "config.py": "from tcwm_rl.loops import run\n",
        "loops/__init__.py": "from tcwm_rl.data import load\n",
        "data/__init__.py": "from . import offline\n",
        "data/offline.py": "def f():\n    from tcwm_rl.modules import Net\n",
        "data/sub/__init__.py": "",
        "data/sub/deep.py": "from ...loops import run\nfrom ..offline import f\n",
        "envs/__init__.py": "import importlib\nimportlib.import_module('tcwm_rl.planners')\n",
        "utils/__init__.py": "from tcwm_rl import config\n",
        "configs/__init__.py": "from tcwm_rl.utils import x\n",
    }
    for name, text in files.items():
        (package / name).parent.mkdir(parents=True, exist_ok=True)
        (package / name).write_text(text)
    assert layer_violations(package) == [
        "tcwm_rl/configs/__init__.py:1: configs is data only but imports tcwm_rl.utils.x",
        "tcwm_rl/data/offline.py:2: data imports tcwm_rl.modules.Net (modules), a layer above data",
        "tcwm_rl/data/sub/deep.py:1: data imports tcwm_rl.loops.run (loops), a layer above data",
        "tcwm_rl/envs/__init__.py:2: envs imports tcwm_rl.planners (planners), a layer above envs",
        "tcwm_rl/utils/__init__.py:1: utils imports tcwm_rl.config (recipes), a layer above utils",
    ]


def test_a_package_outside_the_order_fails(tmp_path):
    (tmp_path / "tcwm_rl" / "extras").mkdir(parents=True)
    (tmp_path / "tcwm_rl" / "extras" / "__init__.py").write_text("")
    with pytest.raises(AssertionError, match="tcwm_rl/extras/ is in no layer"):
        layer_violations(tmp_path / "tcwm_rl")


def run_python(code: str) -> dict:
    """Run ``code`` in a fresh interpreter (from the repository root); its last stdout line
    is JSON."""
    env = {**os.environ, "OMP_NUM_THREADS": "1", "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")}
    done = subprocess.run(
        [sys.executable, "-c", textwrap.dedent(code)],
        cwd=ROOT,
        env=env,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert done.returncode == 0, done.stderr
    return json.loads(done.stdout.strip().splitlines()[-1])


def test_lower_packages_import_no_env_suite_and_no_matplotlib():
    imported = run_python(
        f"""
        import importlib, json, sys
        seen, new = set(sys.modules), {{}}
        for name in {LIGHT_PACKAGES!r}:
            importlib.import_module(name)
            new[name] = sorted(
                m for m in set(sys.modules) - seen
                if m.split(".")[0] in {SUITES + ("matplotlib",)!r}
            )
            seen = set(sys.modules)
        print(json.dumps(new))
        """
    )
    assert imported == {name: [] for name in LIGHT_PACKAGES}


def test_plots_keep_the_users_matplotlib_backend(tmp_path):
    result = run_python(
        f"""
        import json, sys
        import matplotlib
        matplotlib.use("svg")
        from tcwm_rl.loops import GoalEvalResult, plot_goal_eval, plot_learning_curve
        curve = plot_learning_curve([0, 10], [1.0, 2.0], {str(tmp_path / "curve.png")!r}, "t", 0.5)
        result = GoalEvalResult(successes=[True, False])
        history = [{{"update": 1, "pred_mse": 1.0}}, {{"update": 2, "pred_mse": 0.5}}]
        goal = plot_goal_eval(history, result, result, {str(tmp_path / "goal.png")!r}, "t")
        print(json.dumps({{
            "backend": matplotlib.get_backend(),
            "pyplot": "matplotlib.pyplot" in sys.modules,
            "png": [open(p, "rb").read(8) == b"\\x89PNG\\r\\n\\x1a\\n" for p in (curve, goal)],
        }}))
        """
    )
    assert result == {"backend": "svg", "pyplot": False, "png": [True, True]}
