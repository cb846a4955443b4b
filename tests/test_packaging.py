"""`pip install .` without extras gives working tools: what the code imports is in [project] dependencies.

CI (.ci/run) also installs into a fresh venv without extras and starts every console script; these tests catch
the same mistakes in seconds.
"""

import ast
import importlib.metadata
import re
import subprocess
import sys
import tomllib
from pathlib import Path

ROOT = Path(__file__).parents[1]
PACKAGES = ("cdp_sim", "cdp_data", "cdp_train")
PROJECT = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]


def _canonical(distribution: str) -> str:
    return re.sub(r"[-_.]+", "-", distribution).lower()


def _requirement_name(requirement: str) -> str:
    return _canonical(re.match(r"[A-Za-z0-9][A-Za-z0-9._-]*", requirement).group())


def _third_party_imports() -> dict[str, list[str]]:
    """Top-level module name → package files importing it. Imports inside functions count too: they run as soon
    as a command reaches them."""
    imports: dict[str, list[str]] = {}
    for package in PACKAGES:
        for path in sorted((ROOT / package).rglob("*.py")):
            for node in ast.walk(ast.parse(path.read_text(), str(path))):
                if isinstance(node, ast.Import):
                    modules = [alias.name for alias in node.names]
                elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
                    modules = [node.module]
                else:
                    continue
                for top in {m.split(".")[0] for m in modules}:
                    if top not in sys.stdlib_module_names and top not in PACKAGES and top != "__future__":
                        imports.setdefault(top, []).append(str(path.relative_to(ROOT)))
    return imports


def test_every_third_party_import_comes_from_a_main_dependency_not_an_extra():
    imports = _third_party_imports()
    assert {"numpy", "mujoco", "rosbags", "torch"} <= set(imports)
    main = {_requirement_name(r) for r in PROJECT["dependencies"]}
    providers = importlib.metadata.packages_distributions()
    missing = {module: (sorted(providers.get(module, ["not installed"])), files[0])
               for module, files in imports.items()
               if not {_canonical(d) for d in providers.get(module, [])} & main}
    assert not missing, f"imported by the package but not in [project] dependencies: {missing}"


def test_every_console_script_and_controller_entry_point_resolves():
    targets = list(PROJECT["scripts"].values()) + list(PROJECT["entry-points"]["contactdp.controllers"].values())
    # A fresh interpreter, as a console script gets: this test process may already hold modules or a GL context.
    check = ("import importlib, sys\n"
             "for target in sys.argv[1:]:\n"
             "    module, _, attribute = target.partition(':')\n"
             "    assert callable(getattr(importlib.import_module(module), attribute)), target\n")
    result = subprocess.run([sys.executable, "-c", check, *targets], cwd=ROOT, capture_output=True, text=True)
    assert result.returncode == 0, result.stderr[-2000:]
