"""Malformed plug-in: registers something that is not a factory."""

from fp_adapter.plugins.hookspecs import hookimpl


@hookimpl
def fp_register_global_policies(register):
    register("not-a-factory", 42)
