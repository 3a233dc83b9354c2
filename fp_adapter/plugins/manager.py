"""The plug-in manager: one pluggy ``PluginManager`` with fp_adapter's hook specifications.

Plug-ins come from three places (in this order):

* **built-ins**: the modules of :data:`BUILTIN_PLUGINS`, registered under their module name, and
  the entry points of fp_adapter's own distribution (:data:`OWN_DISTRIBUTION`), registered under
  the entry point's name: the simulator, ``fp_adapter_sims``, is one, so that fp_adapter never
  imports it;
* **entry points** of the group :data:`ENTRY_POINT_GROUP` (``"fp_adapter"``) of installed
  distributions, registered under the entry point's name (``[project.entry-points.fp_adapter]``
  in a plug-in's ``pyproject.toml``; ``fp-adapter wrap FILE --save-plugin DIR`` writes one);
* **files**: a ``.py`` file given by path (``fp-adapter wrap FILE``, :func:`load_plugin_file`, or
  the files listed in :data:`ENV_PLUGINS`), registered under the file's stem.

Environment variables:

* ``FP_ADAPTER_DISABLE_PLUGIN_AUTOLOAD=1`` (:data:`ENV_DISABLE_AUTOLOAD`): skip other
  distributions' entry points and :data:`ENV_PLUGINS` (built-ins and files given explicitly still
  load);
* ``FP_ADAPTER_BLOCK_PLUGINS=name1,name2`` (:data:`ENV_BLOCK`): never register plug-ins of these
  names (entry-point names, built-in module names or file stems);
* ``FP_ADAPTER_PLUGINS=/path/a.py:/path/b.py`` (:data:`ENV_PLUGINS`, ``os.pathsep``-separated):
  plug-in files to load in every process (e.g. one that adds a CLI command).

Every problem with a plug-in raises :class:`PluginError`, whose message names the plug-in (its
file where there is one), the hook and what is wrong, in one line; the CLI turns it into exit code
2 (a traceback only with ``--debug``). :func:`check_pending` validates a manager: every hook
implementation must match a specification, and every ``fp_register_*`` implementation must
register well-formed entries.
"""

from __future__ import annotations

import difflib
import functools
import hashlib
import importlib
import importlib.metadata
import importlib.util
import inspect
import os
import sys
import traceback
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from types import ModuleType
from typing import Any

import pluggy

from fp_adapter.plugins import hookspecs

__all__ = [
    "get_plugin_manager",
    "make_plugin_manager",
    "load_plugin_file",
    "check_pending",
    "list_plugins",
    "registrations",
    "register_plugin_commands",
    "make_from_registry",
    "import_plugin_file",
    "plugin_source",
    "PluginError",
    "PluginInfo",
    "Registration",
    "FPPluginManager",
    "BUILTIN_PLUGINS",
    "ENTRY_POINT_GROUP",
    "ENV_DISABLE_AUTOLOAD",
    "ENV_BLOCK",
    "ENV_PLUGINS",
    "REGISTER_HOOKS",
    "OWN_DISTRIBUTION",
    "TASK_MEMBERS",
    "resolve_task_name",
]

#: Modules holding the built-in hook implementations.
BUILTIN_PLUGINS: tuple[str, ...] = ("fp_adapter.plugins.builtin", "fp_adapter.frames.power_source")

ENTRY_POINT_GROUP = "fp_adapter"
#: The distribution whose own entry points of :data:`ENTRY_POINT_GROUP` are built-ins.
OWN_DISTRIBUTION = "fp-adapter"
ENV_DISABLE_AUTOLOAD = "FP_ADAPTER_DISABLE_PLUGIN_AUTOLOAD"
ENV_BLOCK = "FP_ADAPTER_BLOCK_PLUGINS"
ENV_PLUGINS = "FP_ADAPTER_PLUGINS"

#: The registration hooks and the kind of thing each registers.
REGISTER_HOOKS: dict[str, str] = {
    "global_policies": "fp_register_global_policies",
    "backends": "fp_register_backends",
    "tasks": "fp_register_tasks",
    "robots": "fp_register_robots",
}
_LABEL = {"global_policies": "policy", "backends": "backend", "tasks": "task", "robots": "robot"}


class PluginError(ValueError):
    """A broken plug-in. ``source``: its file (or entry point / module); ``hook``: the hook or
    step that failed (``import``, a hook name, ``policy 'x'``, ...); ``problem``: what is wrong."""

    def __init__(self, source: str | os.PathLike, hook: str, problem: str) -> None:
        self.source = str(source)
        self.hook = hook
        self.problem = " ".join(str(problem).split())  # one line
        super().__init__(f"plug-in {self.source} [{hook}]: {self.problem}")


@dataclass(frozen=True)
class PluginInfo:
    """Where a registered plug-in came from. ``origin``: ``built-in``, ``entry point`` or
    ``file``; ``source``: file path, or ``module`` / ``entry point = value``."""

    name: str
    origin: str
    module: str
    source: str
    version: str | None
    path: str | None = None
    distribution: str | None = None


@dataclass(frozen=True)
class Registration:
    """One thing a plug-in registered through an ``fp_register_*`` hook."""

    kind: str
    name: str
    factory: Any
    description: str
    plugin: str
    source: str
    hook: str
    extra: dict = field(default_factory=dict)


class FPPluginManager(pluggy.PluginManager):
    """A pluggy manager that remembers each plug-in's origin (:attr:`info`)."""

    def __init__(self) -> None:
        super().__init__(hookspecs.PROJECT)
        self.add_hookspecs(hookspecs)
        self.info: dict[str, PluginInfo] = {}
        self.blocked_names: frozenset[str] = frozenset()

    def add_plugin(self, obj: Any, info: PluginInfo) -> bool:
        """Validate ``obj``'s hook implementations and register it; False when it is blocked."""
        if info.name in self.blocked_names or self.is_blocked(info.name):
            return False
        if info.name in self.info:
            raise PluginError(info.source, "register",
                              f"a plug-in named {info.name!r} is already loaded from "
                              f"{self.info[info.name].source}")
        _validate_hookimpls(self, obj, info.source)
        try:
            self.register(obj, name=info.name)
        except pluggy.PluginValidationError as exc:
            raise PluginError(info.source, "register", str(exc)) from exc
        self.info[info.name] = info
        return True


def plugin_source(pm: pluggy.PluginManager, plugin_name: str) -> str:
    """The file (or module / entry point) a registered plug-in came from, for messages."""
    info = getattr(pm, "info", {}).get(plugin_name)
    return info.source if info is not None else plugin_name


def _spec_args(pm: pluggy.PluginManager, hook: str) -> tuple[str, ...] | None:
    caller = getattr(pm.hook, hook, None)
    spec = getattr(caller, "spec", None)
    return None if spec is None else tuple(spec.argnames)


def _validate_hookimpls(pm: pluggy.PluginManager, obj: Any, source: str) -> None:
    """Every ``@hookimpl`` of ``obj`` names a known hook and only the spec's arguments; a public
    ``fp_*`` function without the marker is reported too (a forgotten decorator)."""
    known = [n for n in dir(hookspecs) if n.startswith("fp_")]
    for attr in dir(obj):
        try:
            opts = pm.parse_hookimpl_opts(obj, attr)
        except Exception:  # noqa: BLE001 - a property that raises is not a hook implementation
            opts = None
        if opts is None:
            fn = getattr(obj, attr, None)
            if attr in known and callable(fn):
                raise PluginError(source, attr, "function is not marked with @hookimpl "
                                                "(from fp_adapter.plugins.hookspecs import hookimpl)")
            continue
        hook = opts.get("specname") or attr
        spec = _spec_args(pm, hook)
        if spec is None:
            if opts.get("optionalhook"):
                continue
            near = difflib.get_close_matches(hook, known, n=1)
            hint = f"; did you mean {near[0]}?" if near else f"; hooks are {', '.join(known)}"
            raise PluginError(source, hook, f"no such hook{hint}")
        fn = getattr(obj, attr)
        try:
            params = inspect.signature(fn).parameters
        except (TypeError, ValueError) as exc:
            raise PluginError(source, hook, f"cannot read the signature: {exc}") from exc
        names = [n for n, p in params.items()
                 if p.kind in (p.POSITIONAL_OR_KEYWORD, p.KEYWORD_ONLY)]
        extra = [n for n in names if n not in spec]
        if extra or any(p.kind in (p.VAR_POSITIONAL, p.VAR_KEYWORD) for p in params.values()):
            raise PluginError(source, hook, f"takes ({', '.join(params)}) but the hook's "
                                            f"arguments are ({', '.join(spec)})")


# -- loading ------------------------------------------------------------------------------------
def _blocked_from_env() -> frozenset[str]:
    raw = os.environ.get(ENV_BLOCK, "")
    return frozenset(n.strip() for n in raw.split(",") if n.strip())


def _autoload_disabled() -> bool:
    return os.environ.get(ENV_DISABLE_AUTOLOAD, "").strip().lower() not in ("", "0", "false", "no")


def _where(exc: BaseException, path: Path) -> str:
    """``line N`` of the innermost traceback frame inside ``path``, or ``""``."""
    for fr in reversed(traceback.extract_tb(exc.__traceback__)):
        try:
            if Path(fr.filename).resolve() == path:
                return f"line {fr.lineno}: "
        except OSError:
            continue
    return ""


def _normalised(dist_name: str) -> str:
    return "-".join(dist_name.replace("_", "-").replace(".", "-").lower().split("-"))


def _is_own(ep: importlib.metadata.EntryPoint) -> bool:
    """Whether ``ep`` belongs to fp_adapter's own distribution (:data:`OWN_DISTRIBUTION`)."""
    name = getattr(getattr(ep, "dist", None), "name", None)
    return name is not None and _normalised(name) == _normalised(OWN_DISTRIBUTION)


def _load_builtins(pm: FPPluginManager) -> None:
    from fp_adapter import __version__

    for name in BUILTIN_PLUGINS:
        try:
            mod = importlib.import_module(name)
        except Exception as exc:
            raise PluginError(name, "import", f"{type(exc).__name__}: {exc}") from exc
        pm.add_plugin(mod, PluginInfo(name, "built-in", name, name, __version__,
                                      getattr(mod, "__file__", None)))
    _load_entry_points(pm, own=True)


def _load_entry_points(pm: FPPluginManager, own: bool = False) -> None:
    """Register the entry points of :data:`ENTRY_POINT_GROUP`: fp_adapter's own distribution's
    (``own``, as built-ins) or every other distribution's."""
    for ep in importlib.metadata.entry_points(group=ENTRY_POINT_GROUP):
        if _is_own(ep) != own or ep.name in pm.blocked_names:
            continue
        if own and ep.name in pm.info:
            continue  # seen twice: two metadata copies of fp_adapter's own distribution
        dist = getattr(ep, "dist", None)
        dist_name = getattr(dist, "name", None) if dist is not None else None
        version = getattr(dist, "version", None) if dist is not None else None
        source = f"entry point {ep.name} = {ep.value}" + (f" ({dist_name})" if dist_name else "")
        try:
            obj = ep.load()
        except Exception as exc:
            raise PluginError(source, "import", f"{type(exc).__name__}: {exc}") from exc
        mod = obj.__name__ if isinstance(obj, ModuleType) else getattr(obj, "__module__", ep.value)
        path = getattr(obj, "__file__", None) or getattr(sys.modules.get(mod), "__file__", None)
        pm.add_plugin(obj, PluginInfo(ep.name, "built-in" if own else "entry point", mod, source,
                                      version, path, dist_name))


def _module_name_for(path: Path) -> str:
    digest = hashlib.sha1(str(path).encode()).hexdigest()[:10]
    stem = "".join(c if c.isalnum() or c == "_" else "_" for c in path.stem)
    return f"fp_adapter_plugin_{stem}_{digest}"


def import_plugin_file(path: str | os.PathLike) -> ModuleType:
    """Import a plug-in file as a fresh module (its directory is appended to ``sys.path`` so it
    can import its neighbours). Errors name the file: :class:`PluginError` (hook ``import``)."""
    p = Path(path).expanduser()
    if not p.is_file():
        raise FileNotFoundError(f"plug-in file {path} does not exist")
    p = p.resolve()
    if p.suffix != ".py":
        raise PluginError(p, "import", "a plug-in file must be a .py file")
    name = _module_name_for(p)
    spec = importlib.util.spec_from_file_location(name, p)
    if spec is None or spec.loader is None:
        raise PluginError(p, "import", "cannot create a module spec for this file")
    module = importlib.util.module_from_spec(spec)
    if str(p.parent) not in sys.path:
        sys.path.append(str(p.parent))
    sys.modules[name] = module
    try:
        spec.loader.exec_module(module)
    except SyntaxError as exc:
        sys.modules.pop(name, None)
        raise PluginError(p, "import", f"syntax error at line {exc.lineno}: {exc.msg}") from exc
    except Exception as exc:
        sys.modules.pop(name, None)
        raise PluginError(p, "import", f"{_where(exc, p)}{type(exc).__name__}: {exc}") from exc
    return module


def load_plugin_file(pm: FPPluginManager, path: str | os.PathLike) -> tuple[ModuleType, PluginInfo]:
    """Import the plug-in file ``path`` and register it in ``pm`` under its stem; returns the
    module and its :class:`PluginInfo`. A file already registered is returned as it is."""
    p = Path(path).expanduser().resolve() if Path(path).expanduser().exists() else Path(path)
    for info in pm.info.values():
        if info.path is not None and Path(info.path).resolve() == p:
            return pm.get_plugin(info.name), info
    if p.stem in pm.blocked_names:
        raise PluginError(p, "register", f"{p.stem!r} is blocked by {ENV_BLOCK}")
    module = import_plugin_file(p)
    info = PluginInfo(p.stem, "file", module.__name__, str(p),
                      _str_or_none(getattr(module, "__version__", None)), str(p))
    pm.add_plugin(module, info)
    return module, info


def _str_or_none(v: Any) -> str | None:
    return None if v is None else str(v)


def make_plugin_manager(autoload: bool | None = None,
                        blocked: frozenset[str] | None = None) -> FPPluginManager:
    """A fresh manager with the built-ins and (unless ``autoload`` is False, or None and
    :data:`ENV_DISABLE_AUTOLOAD` is set) the entry points and :data:`ENV_PLUGINS` files, minus the
    ``blocked`` names (default: :data:`ENV_BLOCK`); validated with :func:`check_pending`."""
    pm = FPPluginManager()
    pm.blocked_names = _blocked_from_env() if blocked is None else frozenset(blocked)
    for name in pm.blocked_names:
        pm.set_blocked(name)
    _load_builtins(pm)
    if autoload is None:
        autoload = not _autoload_disabled()
    if autoload:
        _load_entry_points(pm)
        for item in os.environ.get(ENV_PLUGINS, "").split(os.pathsep):
            if item.strip():
                load_plugin_file(pm, item.strip())
    check_pending(pm)
    return pm


@functools.lru_cache(maxsize=1)
def get_plugin_manager() -> FPPluginManager:
    """The process-wide plug-in manager (built-ins, entry points, :data:`ENV_PLUGINS`), validated.
    A failure is not cached: the next call tries again."""
    return make_plugin_manager()


# -- validation and registries --------------------------------------------------------------------
def check_pending(pm: pluggy.PluginManager | None = None) -> None:
    """Validate ``pm`` (default: the process-wide one): every hook implementation matches a
    specification, and every registration hook registers well-formed, uniquely named entries.
    Raises :class:`PluginError` naming the plug-in, the hook and the problem."""
    pm = get_plugin_manager() if pm is None else pm
    for name, plugin in pm.list_name_plugin():
        if plugin is None:
            continue
        _validate_hookimpls(pm, plugin, plugin_source(pm, name))
    try:
        pm.check_pending()
    except pluggy.PluginValidationError as exc:
        name = pm.get_name(exc.plugin) or "?"
        raise PluginError(plugin_source(pm, name), "check_pending", str(exc)) from exc
    for kind in REGISTER_HOOKS:
        registrations(kind, pm)


def _check_name(name: Any, source: str, hook: str) -> str:
    if not isinstance(name, str) or not name.strip() or any(c.isspace() for c in name):
        raise PluginError(source, hook, f"register(): name must be a non-empty string without "
                                        f"spaces, got {name!r}")
    return name


#: What a registered task class has (the interface of ``fp_adapter_sims.tasks.base.Task``, which a
#: task usually subclasses; checked by name so that fp_adapter never imports the simulator).
TASK_MEMBERS: tuple[str, ...] = (
    "stages", "half_credit", "tool", "duration_s", "force_band_n", "variants", "contact_limits",
    "power_source_prior", "set_variant", "sample", "build", "start_pose", "update_stages",
    "gt_frame", "privileged", "phase", "metrics", "reset_tracker")


def _check_factory(kind: str, factory: Any, name: str, source: str, hook: str) -> None:
    if kind == "tasks":
        if not isinstance(factory, type):
            raise PluginError(source, hook, f"register({name!r}, ...): expected a task class "
                                            f"(a subclass of fp_adapter_sims.tasks.base.Task), got "
                                            f"{factory!r}")
        missing = [m for m in TASK_MEMBERS if not hasattr(factory, m)]
        if missing:
            raise PluginError(source, hook, f"register({name!r}, ...): {factory.__name__} is not "
                                            f"a task class (a subclass of fp_adapter_sims.tasks."
                                            f"base.Task): it has no {', '.join(missing)}")
        return
    if not callable(factory):
        raise PluginError(source, hook, f"register({name!r}, ...): factory is not callable "
                                        f"({type(factory).__name__})")


def registrations(kind: str, pm: pluggy.PluginManager | None = None,
                  plugin: str | None = None) -> dict[str, Registration]:
    """Everything registered through the ``kind`` hook (``global_policies``, ``backends``,
    ``tasks``, ``robots``), by name; only plug-in ``plugin``'s when given. Each implementation
    is called on its own so that every entry and every error names its plug-in."""
    if kind not in REGISTER_HOOKS:
        raise ValueError(f"unknown registration kind {kind!r}; kinds are {sorted(REGISTER_HOOKS)}")
    pm = get_plugin_manager() if pm is None else pm
    hook = REGISTER_HOOKS[kind]
    out: dict[str, Registration] = {}
    for impl in getattr(pm.hook, hook).get_hookimpls():  # registration order (trylast first)
        if plugin is not None and impl.plugin_name != plugin:
            continue
        source = plugin_source(pm, impl.plugin_name)
        out.update(_call_register_impl(kind, hook, impl, source, out))
    return out


def resolve_task_name(name: str, pm: pluggy.PluginManager | None = None) -> str:
    """The registered name of task ``name``: the name itself or an alias (``register(...,
    aliases=(...))``; ``flip`` is ``push-and-flip``'s). The one resolver of every command that takes
    a task, so an alias works everywhere or nowhere. Raises ``ValueError`` naming the unknown name
    and listing every accepted one."""
    if not isinstance(name, str):
        raise ValueError(f"task name must be a str, got {type(name).__name__}")
    regs = registrations("tasks", pm)
    if name in regs:
        return name
    aliases = {a: n for n, reg in regs.items() for a in reg.extra.get("aliases", ())}
    if name in aliases:
        return aliases[name]
    if not regs:
        raise ValueError(f"unknown task {name!r}: no tasks are registered (the simulator registers "
                         f"them as an entry point of the {OWN_DISTRIBUTION} distribution: is it "
                         f"installed, e.g. pip install -e ., and not blocked by {ENV_BLOCK}?)")
    listed = [f"{a} (= {c})" for a, c in sorted(aliases.items())]
    raise ValueError(f"unknown task {name!r}; tasks are {', '.join(sorted(regs))}"
                     + (f"; aliases {', '.join(listed)}" if listed else ""))


def _call_register_impl(kind: str, hook: str, impl, source: str,
                        seen: dict[str, Registration]) -> dict[str, Registration]:
    got: dict[str, Registration] = {}

    def register(name: str, factory: Any, description: str = "", **extra: Any) -> None:
        """Record one entry (the ``register`` handed to a registration hook)."""
        name = _check_name(name, source, hook)
        _check_factory(kind, factory, name, source, hook)
        allowed = {"global_policies": {"privileged"}, "tasks": {"aliases"}}.get(kind, set())
        unknown = set(extra) - allowed
        if unknown:
            raise PluginError(source, hook, f"register({name!r}, ...): unknown keyword(s) "
                                            f"{sorted(unknown)}")
        if "aliases" in extra:
            aliases = extra["aliases"]
            if isinstance(aliases, str) or not all(
                    isinstance(a, str) and a.strip() and not any(c.isspace() for c in a)
                    for a in aliases):
                raise PluginError(source, hook, f"register({name!r}, ...): aliases must be "
                                                f"names without spaces, got {aliases!r}")
            extra = {**extra, "aliases": tuple(aliases)}
        if not isinstance(description, str):
            raise PluginError(source, hook, f"register({name!r}, ...): description must be a "
                                            f"string")
        if not description:  # default: the first line of the factory's own docstring
            doc = getattr(factory, "__dict__", {}).get("__doc__") or (
                factory.__doc__ if inspect.isfunction(factory) else None)
            description = (doc or "").strip().splitlines()[0] if (doc or "").strip() else ""
        prev = seen.get(name) or got.get(name)
        if prev is not None:
            raise PluginError(source, hook, f"{_LABEL[kind]} {name!r} is already registered by "
                                            f"{prev.source}")
        got[name] = Registration(kind, name, factory, description, impl.plugin_name, source,
                                 hook, dict(extra))

    kwargs = {a: register for a in impl.argnames if a == "register"}
    try:
        res = impl.function(**kwargs)
    except PluginError:
        raise
    except Exception as exc:
        raise PluginError(source, hook, f"raised {type(exc).__name__}: {exc}") from exc
    if res is not None:
        raise PluginError(source, hook, f"returned {type(res).__name__}; a registration hook "
                                        f"calls register(...) and returns None")
    return got


def _command_tree(group, prefix: str = "") -> dict[str, Any]:
    """Every command under the click ``group`` by its full name (``"bench dtw"``)."""
    out: dict[str, Any] = {}
    for name, cmd in group.commands.items():
        out[prefix + name] = cmd
        if hasattr(cmd, "commands"):
            out.update(_command_tree(cmd, f"{prefix}{name} "))
    return out


def _restore_commands(group, tree: dict[str, Any], prefix: str = "") -> None:
    """Put back the commands of ``group`` (and its subgroups) as ``tree`` (:func:`_command_tree`)
    had them."""
    group.commands.clear()
    group.commands.update({n[len(prefix):]: c for n, c in tree.items()
                           if n.startswith(prefix) and " " not in n[len(prefix):]})
    for name, cmd in group.commands.items():
        if hasattr(cmd, "commands"):
            _restore_commands(cmd, tree, f"{prefix}{name} ")


def register_plugin_commands(cli, pm: pluggy.PluginManager | None = None) -> list[str]:
    """Let every ``fp_register_commands`` implementation add commands to the click group
    ``cli`` or to its subgroups (``cli.commands["bench"]``); returns the full names added
    (``"collect"``, ``"bench controller"``). Replacing an existing command is an error."""
    pm = get_plugin_manager() if pm is None else pm
    added: list[str] = []
    for impl in pm.hook.fp_register_commands.get_hookimpls():
        source = plugin_source(pm, impl.plugin_name)
        before = _command_tree(cli)
        try:
            res = impl.function(**{a: cli for a in impl.argnames if a == "cli"})
        except Exception as exc:
            _restore_commands(cli, before)
            raise PluginError(source, "fp_register_commands",
                              f"raised {type(exc).__name__}: {exc}") from exc
        after = _command_tree(cli)
        clash = [n for n, c in after.items() if n in before and before[n] is not c]
        if clash or res is not None:
            _restore_commands(cli, before)
            problem = (f"replaces the existing command(s) {', '.join(sorted(clash))}" if clash
                       else f"returned {type(res).__name__}; add commands to cli and return None")
            raise PluginError(source, "fp_register_commands", problem)
        added += [n for n in after if n not in before]
    return added


def list_plugins(pm: pluggy.PluginManager | None = None) -> list[dict[str, Any]]:
    """Every registered plug-in: name, origin, version, source, path and the hooks it
    implements, in registration order."""
    pm = get_plugin_manager() if pm is None else pm
    out = []
    for name, plugin in pm.list_name_plugin():
        if plugin is None:
            continue
        info = getattr(pm, "info", {}).get(name)
        hooks = sorted(c.name for c in (pm.get_hookcallers(plugin) or []))
        out.append({"name": name, "origin": info.origin if info else "unknown",
                    "version": info.version if info else None,
                    "source": info.source if info else name,
                    "path": info.path if info else None,
                    "distribution": info.distribution if info else None,
                    "hooks": hooks})
    return out


def make_from_registry(kind: str, name: str, pm: pluggy.PluginManager | None = None,
                       **kwargs: Any) -> Any:
    """Build the registered ``kind`` entry ``name`` with ``factory(**kwargs)`` (tasks: the class
    instantiated without arguments). An unknown name lists the registered ones; a factory that
    raises becomes a :class:`PluginError` naming its plug-in."""
    regs = registrations(kind, pm)
    if name not in regs:
        raise ValueError(f"unknown {_LABEL[kind]} {name!r}; registered: "
                         f"{', '.join(sorted(regs)) or 'none'}")
    reg = regs[name]
    call: Callable[..., Any] = reg.factory
    try:
        return call() if kind == "tasks" else call(**kwargs)
    except PluginError:
        raise
    except Exception as exc:
        raise PluginError(reg.source, f"{reg.hook}: {name!r}",
                          f"factory raised {type(exc).__name__}: {exc}") from exc
