"""``fp-adapter wrap``: load a user's policy file, find the policy, validate it on one observation,
run it as the global plug-in in a task, or package it as an installable plug-in.

The steps (:func:`wrap`): load the file as a plug-in (:func:`fp_adapter.plugins.manager.
load_plugin_file`); find its policy (:func:`fp_adapter.plugins.global_policy.find_candidates`: what its
``fp_register_global_policies`` registers, else one object of a supported shape; several is an
error listing them, unless ``policy_name`` names one); build the run
(:func:`fp_adapter.evaluation.run_spec.build_run`, the one builder of every entry point); reset the task
and validate the policy on the first observation (``deadline_s`` for the first inference; chunk shape,
finite values, increasing time stamps, workspace; a policy still running at the deadline is
abandoned); with ``local`` (a local-policy checkpoint) load it (:func:`load_local`), run it once on
the same observation with the phi the global policy gave (:func:`validate_local`: a phi of the
wrong size, an exception or an invalid output is an error naming what the checkpoint needs) and run
the method ``force-policy``, else the method ``method``; then run the trials as a one-worker
evaluation with every option of ``fp-adapter eval`` (:func:`fp_adapter.evaluation.eval_runs.run_eval`).
Trials use held-out test seeds by default (:data:`fp_adapter.data.seeds.TEST_SEED_START`);
``seed_warning`` says when they overlap the demonstrations of a trained component in use
(:func:`seed_sources`). The simulator is closed on every path, errors included.
"""

from __future__ import annotations

import dataclasses
import json
import shutil
from collections.abc import Callable
from pathlib import Path

from fp_adapter.atomic_io import atomic_directory
from fp_adapter.evaluation.run_spec import (  # noqa: F401 - the names this module has always exported
    LOCAL_THREADS,
    LocalPolicyMismatch,
    RunSpec,
    build_run,
    find_policy,
    load_local,
    local_summary,
    pair_phi,
    parse_options,
    phi_source,
    policy_cameras,
    policy_image_size,
    resolve_policy_file,
    seed_sources,
    validate_local,
)
from fp_adapter.plugins.global_policy import Candidate

__all__ = ["wrap", "find_policy", "load_local", "local_summary", "pair_phi", "policy_cameras",
           "policy_image_size", "save_plugin_package", "parse_options", "validate_local",
           "LocalPolicyMismatch", "seed_sources", "phi_source", "LOCAL_THREADS"]


def wrap(spec: RunSpec, save_plugin: str | None = None,
         on_trial: Callable[[dict], None] | None = None) -> dict:
    """Run ``fp-adapter wrap`` (module docstring): the evaluation of ``spec`` in one worker in
    this process (:func:`fp_adapter.evaluation.eval_runs.run_eval`; its result object, arrays still in
    ``per_trial``), or with ``save_plugin`` validate the run and write the package (returns
    ``plugin``, ``policy``, ``validation``, ``package``, ``install``)."""
    from fp_adapter.evaluation.eval_runs import run_eval

    spec = dataclasses.replace(spec, workers=1, executor="local")
    if save_plugin is None:
        return run_eval(spec, on_trial)
    if resolve_policy_file(str(spec.policy))[0] is None:
        raise ValueError("--save-plugin needs a policy FILE to package")
    with build_run(spec) as run:
        report = run.validate()
        cand = run.candidate
        out = save_plugin_package(Path(run.plugin_info.path), Path(save_plugin), run.module, cand)
    return {"plugin": cand.source, "policy": cand.name, "validation": report,
            "package": str(out), "install": f"pip install {out}"}


# -- packaging ----------------------------------------------------------------------------------
_PYPROJECT = """[build-system]
requires = ["setuptools>=68"]
build-backend = "setuptools.build_meta"

[project]
name = "{dist}"
version = "{version}"
description = "fp_adapter global-policy plug-in {name!r}, packaged by `fp-adapter wrap --save-plugin`"
requires-python = ">=3.10"
dependencies = ["fp-adapter"]

[project.entry-points.fp_adapter]
{entry} = "{target}"

[tool.setuptools]
packages = ["{package}"]
"""

_INIT_HOOK = '''"""fp_adapter plug-in {name!r}, packaged by `fp-adapter wrap --save-plugin`
from {src}.

The policy file is ``policy.py``; it implements fp_adapter hooks itself, and the entry point
registers that module.
"""
'''

_INIT_OBJECT = '''"""fp_adapter plug-in {name!r}, packaged by `fp-adapter wrap --save-plugin`
from {src}.

The policy file is ``policy.py``; this module registers its policy object ``{attr}`` through the
``fp_register_global_policies`` hook (run it with ``fp-adapter wrap --policy {name}``).
"""

from fp_adapter.global_policy import register_module_policies
from fp_adapter.hookspecs import hookimpl

from . import policy as _policy


@hookimpl
def fp_register_global_policies(register):
    register_module_policies(_policy, register, name={name!r})
'''

_README = """# {dist}

An fp_adapter global-policy plug-in packaged by `fp-adapter wrap --save-plugin` from `{src}`.

```bash
pip install {dest}
fp-adapter plugins               # lists "{entry}" (origin: entry point)
fp-adapter wrap --policy {name} --task flip --trials 2
```

Only the policy file was packaged (as `{package}/policy.py`): anything it reads from next to the
original file (a checkpoint, a sibling module) must be installed or passed with `--option`.
"""


def _identifier(stem: str) -> str:
    s = "".join(c if c.isalnum() else "_" for c in stem.lower()).strip("_")
    return s if s and not s[0].isdigit() else f"p_{s}"


def save_plugin_package(src: Path, dest: Path, module, cand: Candidate) -> Path:
    """Write an installable plug-in package around the policy file ``src`` into ``dest`` (new or
    empty): ``pyproject.toml`` with an ``fp_adapter`` entry point, the package
    ``fp_adapter_plugin_<stem>`` holding ``policy.py`` (a copy) and ``__init__.py``, and a
    README. Written into a temporary directory and moved into place, so an error leaves
    nothing half-written. Returns ``dest``."""
    from fp_adapter.output_paths import ensure_new_dir

    dest = ensure_new_dir(dest, "--save-plugin")
    ident = _identifier(src.stem)
    package = f"fp_adapter_plugin_{ident}"
    dist = package.replace("_", "-")
    hook_based = cand.kind == "hook" or bool(module is not None and any(
        getattr(getattr(module, a, None), "fp_adapter_impl", None) is not None for a in dir(module)))
    version = str(getattr(module, "__version__", "0.1.0"))
    target = f"{package}.policy" if hook_based else package
    fmt = {"dist": dist, "version": version, "name": cand.name, "entry": ident, "target": target,
           "package": package, "src": src, "attr": cand.name, "dest": dest}
    with atomic_directory(dest) as tmp:
        pkg = tmp / package
        pkg.mkdir()
        shutil.copyfile(src, pkg / "policy.py")
        init = (_INIT_HOOK if hook_based else _INIT_OBJECT).format(**fmt)
        (pkg / "__init__.py").write_text(init)
        (tmp / "pyproject.toml").write_text(_PYPROJECT.format(**fmt))
        (tmp / "README.md").write_text(_README.format(**fmt))
        (tmp / "fp_adapter_plugin.json").write_text(json.dumps(
            {"policy": cand.name, "entry_point": ident, "target": target, "source": str(src)},
            indent=1) + "\n")
    return dest
