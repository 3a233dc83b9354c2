"""The plug-in system, datasette style: every hook has a test named ``test_hook_<hook>`` (checked
by :func:`test_every_hook_has_a_test`) and is documented with its exact signature in
``docs/plugin-hooks.md`` (read from the spec by :func:`test_every_hook_is_documented`)."""

from __future__ import annotations

import importlib
import inspect
import json
import re
import sys
import textwrap
from pathlib import Path

import click
import numpy as np
import pytest
from click.testing import CliRunner

from fp_adapter.cli import cli, main
from fp_adapter.plugins import hookspecs
from fp_adapter.plugins import manager as pmod
from fp_adapter.plugins.manager import (
    PluginError,
    check_pending,
    list_plugins,
    load_plugin_file,
    make_from_registry,
    make_plugin_manager,
    register_plugin_commands,
    registrations,
)

ROOT = Path(__file__).resolve().parents[1]
HOLD = ROOT / "tests" / "plugin_examples" / "hold.py"
HOOKS = sorted(n for n, f in vars(hookspecs).items()
               if n.startswith("fp_") and inspect.isfunction(f))

FAKE_PLUGIN = '''
"""A fake installed plug-in exercising every registration hook."""
import click
import numpy as np

from fp_adapter.plugins.hookspecs import hookimpl
from fp_adapter_sims.tasks.push_and_flip import PushAndFlip

__version__ = "1.2.3"
CALLS = {"backend": 0}


class ShortFlip(PushAndFlip):
    """Push and flip with a 1 s budget (a task plug-in)."""
    name = "short-flip"
    duration_s = 1.0


class FakeArm:
    """A robot plug-in that records the commands it is sent."""
    dt = 0.001

    def __init__(self, **options):
        self.options = options
        self.sent = []

    def read(self):
        from fp_adapter.runtime.robot_interface import RobotReading
        return RobotReading(0.0, np.array([0.5, 0, 0.2, 0, 1, 0, 0.0]), np.zeros(6), np.zeros(6))

    def send(self, cmd):
        self.sent.append(cmd)

    def observation(self):
        return {"t": 0.0, "images": {}}

    def wait(self):
        pass

    def close(self):
        pass


def quiet_pybullet(**config):
    from fp_adapter_sims.scenes import make_backend
    CALLS["backend"] += 1
    config["ft_noise"] = (0.0, 0.0)
    return make_backend("pybullet", **config)


def hold_policy(ctx):
    def policy(obs):
        return {"poses": np.asarray(obs["tcp_pose"], float)[None], "dt": 0.1}
    return policy


@hookimpl
def fp_register_global_policies(register):
    register("ep-hold", hold_policy, description="holds the pose")


@hookimpl
def fp_register_backends(register):
    register("pybullet-quiet", quiet_pybullet, description="PyBullet without F/T noise")


@hookimpl
def fp_register_tasks(register):
    register("short-flip", ShortFlip)


@hookimpl
def fp_register_robots(register):
    register("fake-arm", FakeArm, description="records commands")
    register("angry-arm", angry_arm)


def angry_arm(**options):
    raise TypeError("unexpected option 'speed'")


@hookimpl
def fp_register_commands(cli):
    @cli.command("hello")
    @click.option("--name", default="world")
    def hello(name):
        """Say hello (a plug-in command)."""
        click.echo(f"hello {name}")
'''


def _fake_dist(root: Path, module: str, entry: str, body: str, version: str = "1.2.3") -> None:
    """An installed distribution with an ``fp_adapter`` entry point, on ``root``."""
    (root / f"{module}.py").write_text(textwrap.dedent(body))
    di = root / f"{module}-{version}.dist-info"
    di.mkdir()
    (di / "METADATA").write_text(f"Metadata-Version: 2.1\nName: {module}\nVersion: {version}\n")
    (di / "entry_points.txt").write_text(f"[fp_adapter]\n{entry} = {module}\n")


@pytest.fixture
def fresh(monkeypatch):
    """No inherited plug-in env vars; the process-wide manager and the CLI's plug-in commands
    are rebuilt for the test and restored after it."""
    for var in (pmod.ENV_DISABLE_AUTOLOAD, pmod.ENV_BLOCK, pmod.ENV_PLUGINS):
        monkeypatch.delenv(var, raising=False)
    pmod.get_plugin_manager.cache_clear()
    cli.unload_plugin_commands()
    yield monkeypatch
    pmod.get_plugin_manager.cache_clear()
    cli.unload_plugin_commands()
    for name in [m for m in sys.modules if m.startswith("fake_fp_")]:
        del sys.modules[name]


@pytest.fixture
def installed(tmp_path, fresh):
    """The fake plug-in installed as distribution ``fake_fp_plugin`` (entry point ``fake``)."""
    _fake_dist(tmp_path, "fake_fp_plugin", "fake", FAKE_PLUGIN)
    fresh.syspath_prepend(str(tmp_path))
    return tmp_path


# -- meta tests -----------------------------------------------------------------------------------
def test_every_hook_has_a_test():
    names = {n for n in globals() if n.startswith("test_hook_")}
    missing = [h for h in HOOKS if f"test_hook_{h}" not in names]
    assert HOOKS and not missing, f"hooks without a test_hook_<name>: {missing}"


def test_every_hook_is_documented_with_its_signature():
    doc = (ROOT / "docs" / "plugin-hooks.md").read_text()
    for name in HOOKS:
        args = ", ".join(inspect.signature(getattr(hookspecs, name)).parameters)
        assert f"### {name}({args})" in doc, f"docs/plugin-hooks.md lacks '### {name}({args})'"
    documented = set(re.findall(r"^### (fp_\w+)\(", doc, flags=re.M))
    assert documented == set(HOOKS), f"documented but not specified: {documented - set(HOOKS)}"


def test_every_hook_says_whether_the_first_result_wins():
    pm = make_plugin_manager(autoload=False)
    doc = (ROOT / "docs" / "plugin-hooks.md").read_text()
    sections = dict(re.findall(r"^### (fp_\w+)\(.*?\)\n(.*?)(?=^### |\Z)", doc, flags=re.M | re.S))
    for name in HOOKS:
        first = getattr(pm.hook, name).spec.opts.get("firstresult", False)
        spec_doc = _flat(getattr(hookspecs, name).__doc__)
        phrase = "first result wins" if first else "all implementations are called"
        assert phrase in spec_doc, f"{name}: the spec's docstring must say '{phrase}'"
        assert phrase in _flat(sections[name]), f"{name}: its doc section must say '{phrase}'"


def _flat(text: str) -> str:
    return " ".join(text.replace("*", "").split()).lower()


@pytest.mark.parametrize(("old", "new"), [("fp_adapter.hookspecs", "fp_adapter.plugins.hookspecs"),
                                          ("fp_adapter.global_policy",
                                           "fp_adapter.plugins.global_policy")])
def test_the_paths_plugins_import_re_export_the_same_objects(old, new):
    """Users' plug-ins import ``fp_adapter.hookspecs`` and ``fp_adapter.global_policy``: they
    re-export every public name of the modules under ``fp_adapter.plugins``, as the same objects
    (pluggy's markers included, so a hookimpl marked through either path is this project's)."""
    old_mod, new_mod = importlib.import_module(old), importlib.import_module(new)
    assert old_mod.__all__ == new_mod.__all__
    for name in new_mod.__all__:
        assert getattr(old_mod, name) is getattr(new_mod, name), name
    if old == "fp_adapter.hookspecs":
        assert old_mod.hookimpl.project_name == old_mod.hookspec.project_name == hookspecs.PROJECT
        assert set(HOOKS) <= set(old_mod.__all__)

        class OldPath:
            @old_mod.hookimpl
            def fp_register_tasks(self, register):
                pass

        pm = make_plugin_manager(autoload=False)
        pm.register(OldPath(), name="old-path")
        assert "old-path" in [i.plugin_name for i in pm.hook.fp_register_tasks.get_hookimpls()]


# -- one test per hook ----------------------------------------------------------------------------
def test_hook_fp_register_global_policies(installed):
    pm = make_plugin_manager()
    regs = registrations("global_policies", pm)
    assert regs["ep-hold"].plugin == "fake" and regs["ep-hold"].description == "holds the pose"
    assert "fake_fp_plugin" in regs["ep-hold"].source
    # An installed policy runs by name, without a file.
    rc = main(["wrap", "--policy", "ep-hold", "--max-seconds", "0.3", "--json", "--latency", "0.05"])
    assert rc == 0


def test_hook_fp_register_backends(installed, capsys):
    pm = make_plugin_manager()
    regs = registrations("backends", pm)
    assert {"pybullet", "sapien"} <= set(regs) and regs["pybullet-quiet"].plugin == "fake"
    assert main(["wrap", str(HOLD), "--backend", "pybullet-quiet", "--max-seconds", "0.3",
                 "--json", "--latency", "0.05"]) == 0
    res = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert res["backend"] == "pybullet-quiet"
    assert sys.modules["fake_fp_plugin"].CALLS["backend"] >= 1, "the plug-in's factory built it"


def test_hook_fp_register_tasks(installed, capsys):
    pm = make_plugin_manager()
    regs = registrations("tasks", pm)
    assert {"push-and-flip", "plug"} <= set(regs) and regs["short-flip"].plugin == "fake"
    assert regs["short-flip"].description.startswith("Push and flip with a 1 s budget")
    assert main(["wrap", str(HOLD), "--task",
                 "short-flip", "--json", "--latency", "0.05"]) == 0
    res = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert res["task"] == "short-flip" and res["sim_s"] == pytest.approx(1.0, abs=0.01)


def test_hook_fp_register_robots(installed):
    from fp_adapter.runtime.controller_types import MotionForceCommand
    from fp_adapter.runtime.robot_interface import RobotInterface, SimRobot

    pm = make_plugin_manager()
    regs = registrations("robots", pm)
    assert regs["sim"].plugin == "fp_adapter_sims" and regs["fake-arm"].plugin == "fake"
    assert regs["socket"].plugin == "fp_adapter.plugins.builtin"
    arm = make_from_registry("robots", "fake-arm", pm, host="10.0.0.2")
    assert isinstance(arm, RobotInterface) and arm.options == {"host": "10.0.0.2"}
    sim = make_from_registry("robots", "sim", pm, task="push-and-flip", image_size=32)
    try:
        assert isinstance(sim, SimRobot) and isinstance(sim, RobotInterface)
        r0 = sim.read()
        target = r0.tcp_pose.copy()
        target[2] += 0.01
        sim.send(MotionForceCommand(pose=target))
        for _ in range(300):
            sim.wait()
        r1 = sim.read()
        assert r1.t == pytest.approx(r0.t + 0.3, abs=1e-6)
        assert r1.tcp_pose[2] - r0.tcp_pose[2] > 0.005, "the command moved the simulated arm"
        assert sim.observation()["images"]["global"]["rgb"].shape == (32, 32, 3)
        assert "box" in sim.privileged_at(0.1) and "params" in sim.privileged_at(0.1)
    finally:
        sim.close()
    with pytest.raises(ValueError, match="unknown robot 'ur5'.*fake-arm, sim"):
        make_from_registry("robots", "ur5", pm)


def test_hook_fp_classify_power_source(tmp_path, fresh):
    pm = make_plugin_manager(autoload=False)
    meta = {"power_source_prior": {"push": "dissipative", "flip": "structural"}}
    args = dict(task="push-and-flip", description="", first_image=None, meta=meta)
    builtin = pm.hook.fp_classify_power_source(phase="flip", **args)
    assert builtin == "structural", "the built-in reads the task's prior"
    f = tmp_path / "vlm_stub.py"
    f.write_text(textwrap.dedent('''
        from fp_adapter.plugins.hookspecs import hookimpl
        SEEN = []

        @hookimpl
        def fp_classify_power_source(task, phase, description, first_image, meta):
            SEEN.append(phase)
            return "dissipative" if phase == "flip" else None
    '''))
    module, info = load_plugin_file(pm, f)
    assert info.origin == "file"
    assert pm.hook.fp_classify_power_source(phase="flip", **args) == "dissipative"  # first wins
    assert pm.hook.fp_classify_power_source(phase="push", **args) == "dissipative"  # deferred
    assert module.SEEN == ["flip", "push"]


def test_hook_fp_register_commands(installed, capsys):
    pm = make_plugin_manager()
    group = click.Group("g")
    assert register_plugin_commands(group, pm) == ["collect", "hello"]  # the simulator's, the fake's
    r = CliRunner().invoke(group, ["hello", "--name", "fp"])
    assert r.exit_code == 0 and r.output == "hello fp\n"
    # The real CLI finds it too, lists it, and `plugins` reports it.
    assert main(["hello"]) == 0 and capsys.readouterr().out.strip().endswith("hello world")
    assert main(["plugins", "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["commands"] == [
        "bench controller", "bench robot-loop", "collect", "hello"]
    # A plug-in may not replace a command.
    clash = click.Group("g2")
    clash.add_command(click.Command("hello", callback=lambda: None))
    with pytest.raises(PluginError, match=r"fake_fp_plugin.*fp_register_commands.*replaces the "
                                          r"existing command\(s\) hello"):
        register_plugin_commands(clash, pm)


# -- loading, origins, environment variables --------------------------------------------------------
def test_builtins_load_without_autoload_and_list_their_hooks(fresh):
    pm = make_plugin_manager(autoload=False)
    rows = {p["name"]: p for p in list_plugins(pm)}
    b = rows["fp_adapter.plugins.builtin"]
    assert b["origin"] == "built-in" and b["version"] and b["hooks"] == ["fp_register_robots"]
    sims = rows["fp_adapter_sims"]  # the simulator: this distribution's own entry point
    assert sims["origin"] == "built-in" and sims["distribution"] == "fp-adapter"
    assert sims["hooks"] == ["fp_register_backends", "fp_register_commands",
                             "fp_register_robots", "fp_register_tasks"]
    for name in pmod.BUILTIN_PLUGINS:
        assert rows[name]["origin"] == "built-in"


def test_entry_point_file_and_builtin_origins_in_plugins_json(installed, tmp_path, capsys,
                                                              monkeypatch):
    other = tmp_path / "extra"
    other.mkdir()
    f = other / "my_policy_file.py"
    f.write_text("__version__ = '0.4'\n"
                 "def policy(obs):\n    return {'poses': [obs['tcp_pose']], 'dt': 0.1}\n")
    monkeypatch.setenv(pmod.ENV_PLUGINS, str(f))
    assert main(["plugins", "--json"]) == 0
    rep = json.loads(capsys.readouterr().out)
    rows = {p["name"]: p for p in rep["plugins"]}
    assert rows["fake"]["origin"] == "entry point" and rows["fake"]["version"] == "1.2.3"
    assert rows["fake"]["distribution"] == "fake_fp_plugin"
    assert rows["fake"]["hooks"] == sorted(
        ["fp_register_backends", "fp_register_commands", "fp_register_global_policies",
         "fp_register_robots", "fp_register_tasks"])
    assert rows["my_policy_file"]["origin"] == "file" and rows["my_policy_file"]["version"] == "0.4"
    assert rows["my_policy_file"]["path"] == str(f.resolve())
    assert rows["fp_adapter.plugins.builtin"]["origin"] == "built-in"
    assert rep["registered"]["global_policies"]["ep-hold"]["plugin"] == "fake"
    assert main(["plugins"]) == 0
    text = capsys.readouterr().out
    assert "fake (entry point, version 1.2.3)" in text and "my_policy_file (file" in text


def test_disable_autoload_skips_entry_points(installed, monkeypatch):
    monkeypatch.setenv(pmod.ENV_DISABLE_AUTOLOAD, "1")
    names = {p["name"] for p in list_plugins(make_plugin_manager())}
    assert "fake" not in names and {"fp_adapter.plugins.builtin", "fp_adapter_sims"} <= names
    monkeypatch.setenv(pmod.ENV_DISABLE_AUTOLOAD, "0")
    assert "fake" in {p["name"] for p in list_plugins(make_plugin_manager())}


def test_block_plugins_by_name(installed, tmp_path, monkeypatch):
    monkeypatch.setenv(pmod.ENV_BLOCK, "fake, fp_adapter_sims")
    pm = make_plugin_manager()
    names = {p["name"] for p in list_plugins(pm)}
    assert "fake" not in names and "fp_adapter_sims" not in names
    assert registrations("backends", pm) == {} and registrations("tasks", pm) == {}
    with pytest.raises(ValueError, match="no tasks are registered.*fp-adapter distribution"):
        pmod.resolve_task_name("flip", pm)
    f = tmp_path / "blocked_one.py"
    f.write_text("x = 1\n")
    monkeypatch.setenv(pmod.ENV_BLOCK, "blocked_one")
    with pytest.raises(PluginError, match="blocked_one.*blocked by FP_ADAPTER_BLOCK_PLUGINS"):
        load_plugin_file(make_plugin_manager(), f)


def test_broken_entry_point_names_the_entry_point_and_exits_2(tmp_path, fresh, capsys):
    _fake_dist(tmp_path, "fake_fp_broken", "broken", "raise ImportError('needs torch>=9')\n")
    fresh.syspath_prepend(str(tmp_path))
    with pytest.raises(PluginError, match=r"entry point broken = fake_fp_broken.*\[import\].*"
                                          r"needs torch>=9"):
        make_plugin_manager()
    assert main(["plugins"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "entry point broken" in err[0] and "Traceback" not in err[0]
    fresh.setenv(pmod.ENV_BLOCK, "broken")
    assert main(["plugins"]) == 0, "blocking the broken plug-in by name gets past it"


def test_check_pending_reports_unknown_hooks_and_bad_registrations(fresh):
    pm = make_plugin_manager(autoload=False)

    class Typo:
        @hookspecs.hookimpl
        def fp_register_backend(self, register):
            pass

    pm.register(Typo(), name="typo")  # bypasses add_plugin's checks: check_pending catches it
    with pytest.raises(PluginError, match=r"\[fp_register_backend\]: no such hook; did you mean "
                                          r"fp_register_backends\?"):
        check_pending(pm)
    pm.unregister(name="typo")

    class Returns:
        @hookspecs.hookimpl
        def fp_register_tasks(self, register):
            return ["push-and-flip"]

    pm.register(Returns(), name="returns")
    with pytest.raises(PluginError, match=r"returns \[fp_register_tasks\]: returned list"):
        check_pending(pm)
    pm.unregister(name="returns")

    class Duplicate:
        @hookspecs.hookimpl
        def fp_register_backends(self, register):
            register("pybullet", lambda **kw: None)

    pm.register(Duplicate(), name="dup")
    with pytest.raises(PluginError, match="backend 'pybullet' is already registered by "
                                          "entry point fp_adapter_sims = fp_adapter_sims.plugin"):
        check_pending(pm)
    pm.unregister(name="dup")

    class BadName:
        @hookspecs.hookimpl
        def fp_register_robots(self, register):
            register("my arm", lambda: None)

    pm.register(BadName(), name="badname")
    with pytest.raises(PluginError, match="name must be a non-empty string without spaces"):
        check_pending(pm)
    pm.unregister(name="badname")

    class NotATask:
        @hookspecs.hookimpl
        def fp_register_tasks(self, register):
            register("thing", object)

    pm.register(NotATask(), name="notatask")
    with pytest.raises(PluginError, match="object is not a task class .a subclass of "
                                          "fp_adapter_sims.*it has no stages"):
        check_pending(pm)
    pm.unregister(name="notatask")

    class HalfATask:
        stages = ("push",)

        def build(self, backend, params):
            pass

    class RegistersHalfATask:
        @hookspecs.hookimpl
        def fp_register_tasks(self, register):
            register("half", HalfATask)

    pm.register(RegistersHalfATask(), name="half")
    with pytest.raises(PluginError, match=r"HalfATask is not a task class .*it has no half_credit, "
                                          r"tool, duration_s"):
        check_pending(pm)
    pm.unregister(name="half")

    class BadAliases:
        @hookspecs.hookimpl
        def fp_register_tasks(self, register):
            from fp_adapter_sims.tasks.push_and_flip import PushAndFlip

            register("flip2", PushAndFlip, aliases="f2")  # a string, not a list of names

    pm.register(BadAliases(), name="badaliases")
    with pytest.raises(PluginError, match="aliases must be names without spaces, got 'f2'"):
        check_pending(pm)
    pm.unregister(name="badaliases")
    check_pending(pm)  # clean again


def test_plugin_file_loads_once_and_names_collide_clearly(tmp_path, fresh):
    pm = make_plugin_manager(autoload=False)
    f = tmp_path / "a" / "same.py"
    f.parent.mkdir()
    f.write_text("x = 1\n")
    m1, i1 = load_plugin_file(pm, f)
    m2, i2 = load_plugin_file(pm, f)
    assert m1 is m2 and i1 == i2
    g = tmp_path / "b" / "same.py"
    g.parent.mkdir()
    g.write_text("x = 2\n")
    with pytest.raises(PluginError, match="a plug-in named 'same' is already loaded from"):
        load_plugin_file(pm, g)
    with pytest.raises(FileNotFoundError, match="does not exist"):
        load_plugin_file(pm, tmp_path / "nope.py")


def test_registered_factories_errors_name_the_plugin(installed):
    pm = make_plugin_manager()
    task = make_from_registry("tasks", "short-flip", pm)
    assert task.duration_s == 1.0 and np.isclose(task.force_band_n[0], 8.0)
    with pytest.raises(PluginError, match=r"fake_fp_plugin.*\[fp_register_robots: 'angry-arm'\]: "
                                          r"factory raised TypeError: unexpected option 'speed'"):
        make_from_registry("robots", "angry-arm", pm, speed=1)
