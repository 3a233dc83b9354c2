"""The ``fp-adapter`` command line (click).

Every command that scripts read takes ``--json`` and then prints exactly one JSON object on stdout.
Errors the user can fix exit with code 2 and a one-line message (a traceback only with ``--debug``).

The root group, the error handling and :func:`main` are in :mod:`fp_adapter.cli.group`; the
commands, by family, in :mod:`~fp_adapter.cli.data_commands` (demonstrations),
:mod:`~fp_adapter.cli.training_commands`, :mod:`~fp_adapter.cli.eval_commands` (wrap, eval,
report) and :mod:`~fp_adapter.cli.tool_commands` (doctor, plugins, serve, bench).
"""

from __future__ import annotations

# Importing the command modules registers their commands on the group.
from fp_adapter.cli import data_commands, eval_commands, tool_commands, training_commands  # noqa: F401
from fp_adapter.cli.group import bench, cli, error_message, main

__all__ = ["cli", "bench", "main", "error_message"]
