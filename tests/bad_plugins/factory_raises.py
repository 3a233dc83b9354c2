"""Malformed plug-in: the factory raises (a missing checkpoint)."""

from fp_adapter.plugins.hookspecs import hookimpl


def _load(ctx):
    raise FileNotFoundError("weights.pt not found")


@hookimpl
def fp_register_global_policies(register):
    register("broken-factory", _load)
