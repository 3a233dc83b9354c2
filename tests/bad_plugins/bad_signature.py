"""Malformed plug-in: the hook implementation takes an argument the spec does not have."""

from fp_adapter.plugins.hookspecs import hookimpl


@hookimpl
def fp_register_global_policies(registry):
    registry("bad", lambda ctx: None)
