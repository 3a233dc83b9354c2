"""The hook specifications under the path plug-ins import them from (``from fp_adapter.hookspecs
import hookimpl``): they live in :mod:`fp_adapter.plugins.hookspecs`, and every name here is the
same object (the pluggy markers included), so implementations marked through either path are one
project's hooks."""

from fp_adapter.plugins.hookspecs import (
    PROJECT,
    fp_classify_power_source,
    fp_register_backends,
    fp_register_commands,
    fp_register_global_policies,
    fp_register_robots,
    fp_register_tasks,
    hookimpl,
    hookspec,
)

__all__ = [
    "PROJECT",
    "hookspec",
    "hookimpl",
    "fp_register_global_policies",
    "fp_register_backends",
    "fp_register_tasks",
    "fp_register_robots",
    "fp_classify_power_source",
    "fp_register_commands",
]
