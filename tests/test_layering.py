"""Imports run one way: fp_adapter's runtime never imports the simulators.

Sims are backends and tasks; the controller, the robot interface and the control loop live in
fp_adapter, which reaches a simulator only through the plug-in registry (the built-in plug-in
registers the sims backends, tasks and the ``sim`` robot). The check reads every module's source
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

#: Modules that may reach sims, and why. Everything else in fp_adapter must not. Keyed by the
#: dotted module name inside fp_adapter (``plugins.builtin`` is ``fp_adapter/plugins/builtin.py``;
#: a package by its name: ``cli`` is ``fp_adapter/cli/__init__.py``).
SIM_FACING = {
    "plugins.builtin": "the built-in plug-in: registers sims' backends, tasks and the sim robot",
    "cli.data_commands": "sim-only commands (collect, tasks)",
    "evaluation.benchmarks": "benchmarks of the simulated controller",
    "evaluation.scheduler_replay": "replays a scheduler trace on a simulated backend",
    "evaluation.eval_runs": "the eval workers over the run builder",
    "evaluation.run_spec": "the run builder: scripted pushes (sims' env.Disturbance), the video "
                           "camera",
    "plugins.manager": "validates task registrations against sims' Task base class",
}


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


RUNTIME = sorted(p for p in PKG.rglob("*.py") if module_name(p) not in SIM_FACING)


@pytest.mark.parametrize("path", RUNTIME, ids=lambda p: str(p.relative_to(ROOT)))
def test_runtime_modules_do_not_import_sims(path):
    assert not sims_imports(path), (f"{path.relative_to(ROOT)} imports sims at "
                                    f"{sims_imports(path)}: reach a simulator through the "
                                    f"plug-in registry (fp_adapter.plugins.builtin)")


def test_the_control_loop_is_among_the_checked_modules():
    names = {module_name(p) for p in RUNTIME}
    assert {"evaluation.rollout", "runtime.robot_interface", "runtime.scheduler",
            "runtime.hybrid_controller", "runtime.socket_robot", "runtime.robot_wire",
            "runtime.contact_limits"} <= names
    assert set(SIM_FACING) <= {module_name(p) for p in PKG.rglob("*.py")}, \
        "an allow-list entry is stale"


#: No module of fp_adapter is longer than this (issue 14: a layout by role, no 2000-line files).
MAX_MODULE_LINES = 750


@pytest.mark.parametrize("path", sorted(PKG.rglob("*.py")), ids=lambda p: str(p.relative_to(ROOT)))
def test_no_module_is_too_long(path):
    n = len(path.read_text().splitlines())
    assert n <= MAX_MODULE_LINES, (f"{path.relative_to(ROOT)} has {n} lines (at most "
                                   f"{MAX_MODULE_LINES}): split it by concern")
