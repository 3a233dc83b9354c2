"""Imports run one way: fp_adapter's runtime never imports the simulators (``sims``).

Sims are backends and tasks; the controller, the robot interface and the control loop live in
fp_adapter, which reaches a simulator only through the plug-in registry (the built-in plug-in
registers the sims backends, tasks and the ``sim`` robot). The check reads every module's source
with ``ast``, so an import inside a function counts as much as one at the top.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PKG = ROOT / "fp_adapter"

#: Modules that may reach sims, and why. Everything else in fp_adapter must not.
SIM_FACING = {
    "builtin_plugins": "the built-in plug-in: registers sims' backends, tasks and the sim robot",
    "cli": "sim-only commands (collect, tasks)",
    "benchmarks": "benchmarks of the simulated controller",
    "scheduler_replay": "replays a scheduler trace on a simulated backend",
    "evaluation": "the eval workers over the run builder",
    "run_spec": "the run builder: scripted pushes (sims.env.Disturbance), the video camera",
    "plugin_manager": "validates task registrations against sims' Task base class",
}


def sims_imports(path: Path) -> list[tuple[int, str]]:
    """``(line, module)`` of every import of ``sims`` or a submodule in the file at ``path``."""
    out = []
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            out += [(node.lineno, a.name) for a in node.names
                    if a.name == "sims" or a.name.startswith("sims.")]
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module and (
                node.module == "sims" or node.module.startswith("sims.")):
            out.append((node.lineno, node.module))
    return out


def test_the_check_sees_imports_at_any_depth(tmp_path):
    f = tmp_path / "m.py"
    f.write_text("import os\n\ndef f():\n    from sims.env import TaskEnv\n    import sims.tasks\n"
                 "from fp_adapter import spatial\n")
    assert sims_imports(f) == [(4, "sims.env"), (5, "sims.tasks")]


RUNTIME = sorted(p for p in PKG.rglob("*.py") if p.relative_to(PKG).with_suffix("").as_posix()
                 .replace("/", ".") not in SIM_FACING)


@pytest.mark.parametrize("path", RUNTIME, ids=lambda p: str(p.relative_to(ROOT)))
def test_runtime_modules_do_not_import_sims(path):
    assert not sims_imports(path), (f"{path.relative_to(ROOT)} imports sims at "
                                    f"{sims_imports(path)}: reach a simulator through the "
                                    f"plug-in registry (fp_adapter.builtin_plugins)")


def test_the_control_loop_is_among_the_checked_modules():
    names = {p.stem for p in RUNTIME}
    assert {"rollout", "robot_interface", "scheduler", "hybrid_controller", "socket_robot",
            "robot_wire", "contact_limits"} <= names
    assert set(SIM_FACING) <= {p.stem for p in PKG.rglob("*.py")}, "an allow-list entry is stale"
