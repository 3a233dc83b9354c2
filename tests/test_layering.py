"""Imports run one way: sims import fp_adapter, and no module of fp_adapter imports the simulator.

Sims are backends and tasks; the controller, the robot interface and the control loop live in
fp_adapter, which reaches a simulator only through the plug-in registry: the simulator's plug-in
(``fp_adapter_sims.plugin``, an entry point of this distribution) registers its backends, tasks,
the ``sim`` robot and the commands that need a simulator. The check reads every module's source
with ``ast``, so an import inside a function counts as much as one at the top.

The folders ``sims/`` and ``plugins/`` install as the packages ``fp_adapter_sims`` and
``fp_adapter_plugins`` (pyproject's ``package-dir``), so that they never clash with another
project's ``sims`` or ``plugins``: a simulator import is an import of ``fp_adapter_sims``.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PKG = ROOT / "fp_adapter"
SIMS = "fp_adapter_sims"  # the import name of sims/


def module_name(path: Path) -> str:
    """The dotted name of ``path`` inside fp_adapter: ``runtime/scheduler.py`` is
    ``runtime.scheduler``, ``cli/__init__.py`` is ``cli``."""
    parts = path.relative_to(PKG).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def sims_imports(path: Path) -> list[tuple[int, str]]:
    """``(line, module)`` of every import of ``fp_adapter_sims`` or a submodule in the file at
    ``path``."""
    out = []
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            out += [(node.lineno, a.name) for a in node.names
                    if a.name == SIMS or a.name.startswith(f"{SIMS}.")]
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module and (
                node.module == SIMS or node.module.startswith(f"{SIMS}.")):
            out.append((node.lineno, node.module))
    return out


def test_the_check_sees_imports_at_any_depth(tmp_path):
    f = tmp_path / "m.py"
    f.write_text("import os\n\ndef f():\n    from fp_adapter_sims.env import TaskEnv\n"
                 "    import fp_adapter_sims.tasks\nfrom fp_adapter import spatial\n"
                 "import fp_adapter_simsx\n")
    assert sims_imports(f) == [(4, "fp_adapter_sims.env"), (5, "fp_adapter_sims.tasks")]


MODULES = sorted(PKG.rglob("*.py"))


@pytest.mark.parametrize("path", MODULES, ids=lambda p: str(p.relative_to(ROOT)))
def test_no_fp_adapter_module_imports_sims(path):
    assert not sims_imports(path), (f"{path.relative_to(ROOT)} imports sims at "
                                    f"{sims_imports(path)}: reach a simulator through the "
                                    f"plug-in registry (fp_adapter_sims.plugin registers it)")


def test_the_check_covers_every_layer():
    names = {module_name(p) for p in MODULES}
    assert {"evaluation.rollout", "evaluation.run_spec", "evaluation.benchmarks",
            "runtime.robot_interface", "runtime.scheduler", "runtime.hybrid_controller",
            "plugins.manager", "plugins.builtin", "cli.data_commands"} <= names


def test_the_simulator_is_an_entry_point_of_this_distribution_loaded_as_a_built_in():
    from fp_adapter.plugins.manager import make_plugin_manager, registrations

    pm = make_plugin_manager(autoload=False)  # other distributions' entry points are off
    info = pm.info["fp_adapter_sims"]
    assert info.origin == "built-in" and info.module == "fp_adapter_sims.plugin"
    assert {r.plugin for r in registrations("tasks", pm).values()} == {"fp_adapter_sims"}
    blocked = make_plugin_manager(autoload=False, blocked=frozenset({"fp_adapter_sims"}))
    assert registrations("tasks", blocked) == {} and registrations("backends", blocked) == {}
    assert set(registrations("robots", blocked)) == {"socket"}


#: No module of fp_adapter is longer than this (issue 14: a layout by role, no 2000-line files).
MAX_MODULE_LINES = 750


@pytest.mark.parametrize("path", sorted(PKG.rglob("*.py")), ids=lambda p: str(p.relative_to(ROOT)))
def test_no_module_is_too_long(path):
    n = len(path.read_text().splitlines())
    assert n <= MAX_MODULE_LINES, (f"{path.relative_to(ROOT)} has {n} lines (at most "
                                   f"{MAX_MODULE_LINES}): split it by concern")
