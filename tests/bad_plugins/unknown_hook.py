"""Malformed plug-in: a hook name with a typo."""

from fp_adapter.plugins.hookspecs import hookimpl


@hookimpl
def fp_register_global_polices(register):
    register("typo", lambda ctx: None)
