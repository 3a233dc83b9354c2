"""The root of the ``fp-adapter`` command line (click): the group every command registers on, the
``bench`` group, the output helpers the commands share, and :func:`main`, the console script,
which turns the errors a user can fix into exit code 2 and a one-line message."""

from __future__ import annotations

import json
import os
import sys
import traceback

import click

from fp_adapter import __version__

BACKENDS = click.Choice(["pybullet", "sapien"])


class PluginCommandsGroup(click.Group):
    """The root group: commands of plug-ins (hook ``fp_register_commands``) are added the first
    time a command is not found among the built-in ones or the commands are listed, so a broken
    plug-in never gets in the way of a built-in command."""

    _plugin_commands_loaded = False
    plugin_commands: tuple[str, ...] = ()

    def _load_plugin_commands(self) -> None:
        if not self._plugin_commands_loaded:
            from fp_adapter.plugins.manager import register_plugin_commands

            self.plugin_commands = tuple(register_plugin_commands(self))
            self._plugin_commands_loaded = True

    def unload_plugin_commands(self) -> None:
        """Remove the commands plug-ins added (at any depth), so that the next lookup registers
        them again from the plug-in manager of that time."""
        for full in self.plugin_commands:
            *path, name = full.split(" ")
            group: click.Group = self
            for part in path:
                group = group.commands[part]  # type: ignore[assignment]
            group.commands.pop(name, None)
        self.plugin_commands = ()
        self._plugin_commands_loaded = False

    def list_commands(self, ctx: click.Context) -> list[str]:
        self._load_plugin_commands()
        return super().list_commands(ctx)

    def get_command(self, ctx: click.Context, cmd_name: str) -> click.Command | None:
        if cmd_name not in self.commands:
            self._load_plugin_commands()
        return super().get_command(ctx, cmd_name)


def _emit(result: dict, as_json: bool) -> None:
    """Print ``result``: one JSON object with ``as_json``, else one ``key: value`` per line."""
    if as_json:
        click.echo(json.dumps(result))
        return
    width = max((len(k) for k in result), default=0)
    for k, v in result.items():
        click.echo(f"{k:>{width}}: {v}")


# Called first in every command that writes, before any expensive work (fp_adapter.output_paths).
def _check_output_dir(path: str | os.PathLike, what: str = "--out") -> None:
    from fp_adapter.output_paths import ensure_writable_dir

    ensure_writable_dir(path, what)


def _check_output_file(path: str | os.PathLike, what: str = "--out") -> None:
    from fp_adapter.output_paths import ensure_writable_file

    ensure_writable_file(path, what)


def _check_new_dir(path: str | os.PathLike, what: str) -> None:
    from fp_adapter.output_paths import ensure_new_dir

    ensure_new_dir(path, what)


@click.group(cls=PluginCommandsGroup, context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(__version__, prog_name="fp-adapter")
@click.option("--debug", is_flag=True, help="Show full tracebacks on errors.")
@click.pass_context
def cli(ctx: click.Context, debug: bool) -> None:
    """fp_adapter: make an existing visuomotor policy good at contact-rich manipulation.

    Implements "Force Policy" (hybrid force-position control under an interaction frame) on top
    of your policy, with PyBullet and SAPIEN stand-ins for a Flexiv arm and its F/T sensor.
    """
    ctx.ensure_object(dict)
    ctx.obj["debug"] = debug


class PluginSubgroup(PluginCommandsGroup):
    """A group of the root that plug-ins may add to (``cli.commands["bench"].add_command``): the
    root's plug-in commands are loaded the first time one of its commands is not found or its
    commands are listed."""

    def _load_plugin_commands(self) -> None:
        cli._load_plugin_commands()


@cli.group(cls=PluginSubgroup)
def bench() -> None:
    """Timing benchmarks; every figure is a ratio measured within one run."""


# Errors the user can fix (bad input, a missing or unwritable file, a policy that fails its
# checks): exit 2 with one line. Anything else is a bug: traceback, exit 1.
USER_ERRORS = (ValueError, OSError, RuntimeError, KeyError)


def error_message(exc: BaseException) -> str:
    """The one-line message of a user error: an ``OSError`` names its path(s) and reason (errno
    text), a ``KeyError`` its key, anything else its text."""
    if isinstance(exc, OSError) and exc.strerror and exc.filename is not None:
        paths = f"{exc.filename}" + (f" -> {exc.filename2}" if exc.filename2 is not None else "")
        return f"{paths}: {exc.strerror}"
    if isinstance(exc, KeyError) and exc.args:
        return str(exc.args[0])
    if isinstance(exc, click.ClickException):
        return exc.format_message()
    return str(exc) or type(exc).__name__


def _json_error(exc: BaseException, as_json: bool) -> None:
    """With ``--json``, stdout still gets exactly one object: ``{"error", "type"}``."""
    if as_json:
        click.echo(json.dumps({"error": error_message(exc), "type": type(exc).__name__}))


def main(argv: list[str] | None = None) -> int:
    """Entry point of the ``fp-adapter`` console script: 0 on success, 2 on a user error (also
    with ``--debug``, which prints the traceback first), 1 on an abort or an internal error
    (traceback). With ``--json`` anywhere in the arguments an error also prints one JSON object
    ``{"error": message, "type": exception class}`` on stdout."""
    args = list(sys.argv[1:] if argv is None else argv)
    debug = "--debug" in args
    as_json = "--json" in args
    try:
        # Without standalone mode click returns a command's ctx.exit(n) code instead of exiting.
        rc = cli.main(args=args, prog_name="fp-adapter", standalone_mode=False)
    except click.exceptions.Exit as exc:
        return exc.exit_code
    except click.Abort as exc:
        _json_error(exc, as_json)
        click.echo("aborted", err=True)
        return 1
    except click.ClickException as exc:
        if debug:
            traceback.print_exc()
        _json_error(exc, as_json)
        exc.show()
        return 2
    except USER_ERRORS as exc:
        if debug:
            traceback.print_exc()
        _json_error(exc, as_json)
        click.echo(f"fp-adapter: error: {error_message(exc)}", err=True)
        return 2
    except Exception as exc:
        _json_error(exc, as_json)
        raise
    return rc if isinstance(rc, int) and not isinstance(rc, bool) else 0
