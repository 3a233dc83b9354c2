"""The console script, the controller benchmark, and the deliberate cv2 resolution."""

from __future__ import annotations

import importlib.metadata as md
import json
import math
import os
import re
import sys
import tempfile
from pathlib import Path

import click
import pytest
from click.testing import CliRunner

from fp_adapter.cli import cli, main

ROOT = Path(__file__).resolve().parents[1]


def _commands(group: click.Group, prefix: tuple[str, ...] = ()):
    """``(path, command)`` of every built-in command, sub-commands of groups included."""
    for name, cmd in sorted(group.commands.items()):
        yield (*prefix, name), cmd
        if isinstance(cmd, click.Group):
            yield from _commands(cmd, (*prefix, name))


def test_help_explains_every_command():
    """Every built-in command (and sub-command) is listed with a summary in its group's help, has
    a help text of its own, and every command of the README's table exists."""
    r = CliRunner().invoke(cli, ["--help"])
    assert r.exit_code == 0
    paths = dict(_commands(cli))
    assert len(paths) >= 15
    for path, cmd in paths.items():
        parent = CliRunner().invoke(cli, [*path[:-1], "--help"])
        assert re.search(rf"^\s+{re.escape(path[-1])}\s+\S", parent.output, re.M), path
        own = CliRunner().invoke(cli, [*path, "--help"])
        assert own.exit_code == 0 and (cmd.help or "").strip(), path
    documented = re.findall(r"^\| `fp-adapter ([a-z-]+)(?: ([a-z-]+))?",
                            (ROOT / "README.md").read_text(), re.M)
    assert documented
    for name, sub in documented:
        path = (name, sub) if sub and isinstance(paths.get((name,)), click.Group) else (name,)
        assert path in paths, f"README documents `fp-adapter {' '.join(path)}`"
    r = CliRunner().invoke(cli, ["bench", "controller", "--help"])
    assert r.exit_code == 0 and "physics_step_us" in r.output


def test_bench_controller_json_keys_and_contact():
    """The benchmark's keys and its contact check; its timings are the figure it reports
    (``make bench``), never asserted here (they depend on the machine's load)."""
    r = CliRunner().invoke(cli, ["bench", "controller", "--ticks", "300", "--blocks", "3",
                                 "--json"])
    assert r.exit_code == 0, r.output
    res = json.loads(r.output.strip().splitlines()[-1])
    assert {"physics_step_us", "full_step_us", "ratio"} <= res.keys()
    assert all(math.isfinite(res[k]) and res[k] > 0
               for k in ("physics_step_us", "full_step_us", "ratio"))
    assert abs(res["contact_force_n"] - 15.0) < 0.5 and not res["fault"]


def test_usage_error_exit_code_2(capsys):
    assert main(["bench", "controller", "--backend", "mujoco"]) == 2


def test_cv2_is_the_headless_build_and_sapien_still_imports():
    assert md.version("opencv-python-headless")
    try:
        md.version("opencv-python")
        gui_installed = True
    except md.PackageNotFoundError:
        gui_installed = False
    assert not gui_installed, "scripts/install.sh must remove opencv-python (see doctor.py)"
    import cv2

    info = cv2.getBuildInformation()
    gui = [ln for ln in info.splitlines() if ln.strip().startswith("GUI:")]
    assert gui and "NONE" in gui[0].upper()
    if _installed("sapien"):  # the optional [sapien] extra (scripts/install.sh installs it)
        import sapien.sensor.depth_processor  # noqa: F401 - sapien's own cv2 user

    from fp_adapter.doctor import cv2_status

    assert cv2_status()["ok"]


def _installed(dist: str) -> bool:
    try:
        md.version(dist)
        return True
    except md.PackageNotFoundError:
        return False


# -- installs that the docs mention -------------------------------------------------------------
def _pyproject() -> dict:
    import tomllib

    return tomllib.loads((ROOT / "pyproject.toml").read_text())


def _names(reqs: list[str]) -> set[str]:
    return {re.split(r"[<>=!~;\[ ]", r, maxsplit=1)[0].lower() for r in reqs}


def test_a_plain_install_never_pulls_the_gui_opencv():
    """sapien requires opencv-python, whose cv2 overwrites the headless one: it is the [sapien]
    extra, so `pip install -e .` and plug-in packages (which depend on plain fp-adapter) stay
    headless; scripts/install.sh (make, CI) installs the extra and repairs cv2."""
    proj = _pyproject()["project"]
    base = _names(proj["dependencies"])
    assert "sapien" not in base and "opencv-python" not in base
    assert "opencv-python-headless" in base
    assert _names(proj["optional-dependencies"]["sapien"]) == {"sapien"}
    install = (ROOT / "scripts" / "install.sh").read_text()
    assert 'extras="test,sapien,serve"' in install and '-e ".[$extras]"' in install
    assert 'extras="$extras,lerobot"' in install  # with the CPU torchvision it needs
    torch_req = next(r for r in proj["dependencies"] if r.startswith("torch"))
    from packaging.specifiers import SpecifierSet

    assert "2.13.0" in SpecifierSet(torch_req[len("torch"):])  # the CPU build install.sh uses


def test_sims_and_plugins_install_under_names_that_cannot_collide():
    """The folders sims/ and plugins/ install as fp_adapter_sims and fp_adapter_plugins (a
    top-level ``sims`` or ``plugins`` would clash with another project's); the package list names
    every package folder under its installed name, and the shipped checkpoints are package data.
    This interpreter's install resolves both names to the folders."""
    import importlib.util

    conf = _pyproject()["tool"]["setuptools"]
    dirs = conf["package-dir"]
    assert dirs == {"fp_adapter_sims": "sims", "fp_adapter_plugins": "plugins"}
    folders = {"fp_adapter": "fp_adapter", **{v: k for k, v in dirs.items()}}
    found = set()
    for top, name in folders.items():
        for init in (ROOT / top).rglob("__init__.py"):
            rel = init.parent.relative_to(ROOT / top).parts
            found.add(".".join((name, *rel)))
    assert set(conf["packages"]) == found
    assert not {"sims", "plugins"} & {p.split(".")[0] for p in conf["packages"]}
    data = conf["package-data"]
    assert set(data) == {"fp_adapter_plugins"}
    for pattern in data["fp_adapter_plugins"]:
        assert list((ROOT / "plugins").glob(pattern)), pattern
    for name, folder in (("fp_adapter_sims", "sims"), ("fp_adapter_plugins", "plugins")):
        spec = importlib.util.find_spec(name)
        assert spec is not None, f"{name} is not installed (pip install -e .)"
        assert Path(spec.origin).resolve() == (ROOT / folder / "__init__.py").resolve()


def test_a_generated_plugin_package_depends_on_plain_fp_adapter(tmp_path, capsys, monkeypatch):
    import tomllib

    monkeypatch.setenv("FP_ADAPTER_DISABLE_PLUGIN_AUTOLOAD", "1")  # an installed copy may clash
    rc = main(["wrap", str(ROOT / "plugins" / "scripted_global.py"), "--save-plugin",
               str(tmp_path / "pkg"), "--json"])
    assert rc == 0, capsys.readouterr().err
    proj = tomllib.loads((tmp_path / "pkg" / "pyproject.toml").read_text())["project"]
    assert proj["dependencies"] == ["fp-adapter"]  # no extras: sapien stays out


def test_missing_sapien_says_how_to_install_it(monkeypatch):
    from fp_adapter_sims import sapien_backend

    monkeypatch.setitem(sys.modules, "sapien", None)  # import sapien -> ModuleNotFoundError
    with pytest.raises(RuntimeError, match=r"sapien: not installed; .*scripts/install\.sh.*"
                                           r"fp-adapter\[sapien\]"):
        sapien_backend._import_sapien()


def test_doctor_is_green_without_sapien(monkeypatch):
    from fp_adapter import doctor

    real = doctor._version
    monkeypatch.setattr(doctor, "_version", lambda d: None if d == "sapien" else real(d))
    rep = doctor.report()
    assert rep["sapien_render"] == {"available": False, "installed": False,
                                    "reason": "sapien not installed (optional: bash "
                                              "scripts/install.sh)"}
    assert rep["cv2"]["ok"]


# -- the error contract -------------------------------------------------------------------------
def test_debug_prints_the_traceback_and_still_exits_2(capsys):
    assert main(["--debug", "label", str(ROOT / "docs")]) == 2
    err = capsys.readouterr().err
    assert "Traceback (most recent call last)" in err
    assert err.strip().splitlines()[-1].startswith("fp-adapter: error: ")
    assert main(["--debug", "bench", "controller", "--backend", "mujoco"]) == 2


def test_json_errors_print_one_error_object_on_stdout(capsys):
    assert main(["bench", "controller", "--backend", "mujoco", "--json"]) == 2
    out = capsys.readouterr().out
    assert json.loads(out) == {"error": "Invalid value for '--backend': 'mujoco' is not one of "
                                        "'pybullet', 'sapien'.", "type": "BadParameter"}
    assert main(["label", str(ROOT / "docs"), "--json"]) == 2
    cap = capsys.readouterr()
    err = json.loads(cap.out)
    assert err["type"] == "ValueError" and "no episode files" in err["error"]
    assert len(cap.err.strip().splitlines()) == 1
    assert main(["inspect", str(ROOT / "docs")]) == 0  # no --json: no error object
    assert not capsys.readouterr().out.lstrip().startswith('{"error"')


def test_os_errors_exit_2_with_one_line_naming_the_path(tmp_path, monkeypatch, capsys):
    import fp_adapter.data.inspection as inspection

    def denied(directory):
        raise PermissionError(13, "Permission denied", str(tmp_path / "episode_000000.h5"))

    monkeypatch.setattr(inspection, "inspect_dir", denied)
    assert main(["inspect", str(tmp_path), "--json"]) == 2
    cap = capsys.readouterr()
    assert cap.err.strip() == f"fp-adapter: error: {tmp_path}/episode_000000.h5: Permission denied"
    assert json.loads(cap.out) == {"error": f"{tmp_path}/episode_000000.h5: Permission denied",
                                   "type": "PermissionError"}
    from fp_adapter.cli import error_message

    assert error_message(OSError(28, "No space left on device", "/d/f")) == \
        "/d/f: No space left on device"
    assert error_message(OSError(30, "Read-only file system", "/a", None, "/b")) == \
        "/a -> /b: Read-only file system"


def test_atomic_write_names_the_path_of_an_os_error(tmp_path, monkeypatch):
    import os as _os

    from fp_adapter.atomic_io import atomic_write

    def full(fd):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(_os, "fsync", full)
    with pytest.raises(OSError, match="No space left") as info:
        atomic_write(tmp_path / "f.json", b"{}")
    assert info.value.filename == str(tmp_path / "f.json")
    assert list(tmp_path.iterdir()) == []  # the temp file is gone too


def test_internal_errors_are_not_user_errors(monkeypatch, capsys):
    import fp_adapter.data.inspection as inspection

    def bug(directory):
        raise TypeError("a bug")

    monkeypatch.setattr(inspection, "inspect_dir", bug)
    with pytest.raises(TypeError, match="a bug"):  # the console script exits 1 with a traceback
        main(["inspect", str(ROOT), "--json"])
    assert json.loads(capsys.readouterr().out) == {"error": "a bug", "type": "TypeError"}


# -- unwritable outputs fail first --------------------------------------------------------------
def _unwritable(tmp_path: Path) -> Path:
    """An existing directory in which no file can be created (chmod for a normal user; as root,
    which ignores permissions, /sys)."""
    d = tmp_path / "ro"
    d.mkdir()
    d.chmod(0o555)
    if not os.access(d, os.W_OK):
        return d
    d.chmod(0o755)
    sysfs = Path("/sys")
    try:
        fd, probe = tempfile.mkstemp(dir=sysfs)
    except OSError:
        return sysfs
    os.close(fd)
    os.unlink(probe)
    pytest.skip("no unwritable directory on this machine")


@pytest.mark.parametrize(("args", "target"), [
    (["collect", "--task", "flip", "--episodes", "1", "--out", "{ro}/demos"],
     "fp_adapter_sims.collect:collect"),
    (["train", "{tmp}", "--out", "{ro}/ck"], "fp_adapter.learning.training:train"),
    (["train-global", "{tmp}", "--out", "{ro}/ck"],
     "fp_adapter.learning.vision_policy:train_vision_policy"),
    (["eval", "--task", "flip", "--policy", "scripted-privileged", "--out", "{ro}/res"],
     "fp_adapter.evaluation.eval_runs:run_eval"),
    (["label", "{ro}"], "fp_adapter.frames.labelling:label_dir"),
    (["plot", "{tmp}", "--episode", "0", "--out", "{ro}/e.png"],
     "fp_adapter.data.reader:list_episodes"),
    (["plot-frames", "{tmp}", "--episode", "0", "--out", "{ro}/f.png"],
     "fp_adapter.data.reader:list_episodes"),
    (["report", "{tmp}", "--out", "{ro}/report.md"], "fp_adapter.evaluation.report:write_report"),
    (["wrap", str(ROOT / "plugins" / "scripted_global.py"), "--save-plugin", "{ro}/pkg"],
     "fp_adapter.evaluation.wrap:wrap"),
])
def test_an_unwritable_output_fails_first_with_one_line(args, target, tmp_path, monkeypatch,
                                                        capsys):
    import importlib

    ro = _unwritable(tmp_path)
    (tmp_path / "in").mkdir()
    module, attr = target.split(":")

    def expensive(*a, **k):
        raise AssertionError(f"{target} ran before the output was checked")

    monkeypatch.setattr(importlib.import_module(module), attr, expensive)
    argv = [a.format(ro=ro, tmp=tmp_path / "in") for a in args]
    assert main(argv + ["--json"] if args[0] not in ("plot", "plot-frames", "report")
                else argv) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("fp-adapter: error: ") and str(ro) in err[0]
    assert "not writable" in err[0]


def test_writable_outputs_are_created_and_left_clean(tmp_path):
    from fp_adapter.output_paths import (
        OutputNotWritable,
        ensure_new_dir,
        ensure_writable_dir,
        ensure_writable_file,
    )

    d = ensure_writable_dir(tmp_path / "a" / "b")
    assert d.is_dir() and list(d.iterdir()) == []  # the probe file is gone
    assert ensure_writable_file(tmp_path / "c" / "r.md") == tmp_path / "c" / "r.md"
    (tmp_path / "file").write_text("x")
    with pytest.raises(OutputNotWritable, match=r"--out .*file: exists and is not a directory"):
        ensure_writable_dir(tmp_path / "file")
    with pytest.raises(OutputNotWritable, match=r"--out .*/file/sub: not writable"):
        ensure_writable_dir(tmp_path / "file" / "sub")
    with pytest.raises(OutputNotWritable, match=r"is a directory, expected a file"):
        ensure_writable_file(tmp_path / "a")
    (tmp_path / "c" / "r.md").write_text("# report")
    with pytest.raises(OutputNotWritable, match=r"--save-plugin .*c: exists and is not an empty"):
        ensure_new_dir(tmp_path / "c", "--save-plugin")
    assert ensure_new_dir(tmp_path / "a" / "b", "--save-plugin") == tmp_path / "a" / "b"


def test_collect_expert_options_are_checked_before_any_episode(tmp_path, capsys):
    out = tmp_path / "demos"
    base = ["collect", "--task", "plug", "--episodes", "1", "--out", str(out)]
    assert main(base + ["--expert-option", "recovery_fraction"]) == 2
    assert "--expert-option 'recovery_fraction': expected KEY=VALUE" in capsys.readouterr().err
    assert main(base + ["--expert-option", "recovery=1", "--json"]) == 2
    err = json.loads(capsys.readouterr().out)["error"]
    assert "the plug expert (PlugExpert) has no option 'recovery'" in err
    assert not out.exists() or not any(out.iterdir()), "nothing is recorded"
