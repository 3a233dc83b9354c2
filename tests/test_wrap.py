"""``fp-adapter wrap``: malformed plug-in files (exit code 2, one line naming the problem, nothing
left running), the scripted stand-in end to end, the documented example, --save-plugin."""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
import threading
from pathlib import Path

import pybullet as pb
import pytest

from fp_adapter.cli import main
from fp_adapter.evaluation.results import json_keys
from fp_adapter.plugins import manager as pmod

ROOT = Path(__file__).resolve().parents[1]
BAD = ROOT / "tests" / "bad_plugins"
HOLD = ROOT / "tests" / "plugin_examples" / "hold.py"

#: file -> what the one-line message must say (besides the file's path).
MALFORMED = {
    "syntax_error.py": r"\[import\]: syntax error at line 4",
    "import_error.py": r"\[import\]: line 3: ModuleNotFoundError: No module named "
                       r"'fp_adapter_no_such_module'",
    "missing_hook.py": r"\[fp_register_global_policies\]: no global policy found",
    "forgotten_decorator.py": r"\[fp_register_global_policies\]: function is not marked with "
                              r"@hookimpl",
    "unknown_hook.py": r"\[fp_register_global_polices\]: no such hook; did you mean "
                       r"fp_register_global_policies\?",
    "bad_signature.py": r"\[fp_register_global_policies\]: takes \(registry\) but the hook's "
                        r"arguments are \(register\)",
    "not_callable_factory.py": r"register\('not-a-factory', \.\.\.\): factory is not callable",
    "factory_raises.py": r"policy 'broken-factory'\]: factory raised FileNotFoundError: "
                         r"weights.pt not found",
    "wrong_shape.py": r"\[object 'policy' \(native\)\]: __call__\(\) output: malformed: poses has "
                      r"shape \(10, 6\)",
    "nan_output.py": r"__call__\(\) output: nonfinite: poses contains NaN or inf",
    "reset_raises.py": r"reset\(\) raised RuntimeError: CUDA device not found",
    "call_raises.py": r"__call__\(\) raised KeyError: 'side_camera'",
    "too_slow.py": r"first inference did not finish within the validation deadline of 0\.30 s "
                   r"\(--deadline\): abandoned it",
    "two_candidates.py": r"2 candidate policies: hold \(object 'hold' \(callable\)\), down "
                         r"\(object 'down' \(native\)\); keep one or choose with --policy NAME",
    "time_not_increasing.py": r"output: malformed: times are not strictly increasing",
    "outside_workspace.py": r"output: workspace: a position lies outside",
}


def _pybullet_clients() -> set[int]:
    return {i for i in range(1024) if pb.getConnectionInfo(i)["isConnected"]}


@pytest.fixture(autouse=True)
def _no_plugin_env(monkeypatch):
    """No inherited plug-in env vars; the process-wide manager and the CLI's plug-in commands
    are rebuilt for each test (a test may install a plug-in on sys.path)."""
    from fp_adapter.cli import cli

    for var in (pmod.ENV_DISABLE_AUTOLOAD, pmod.ENV_BLOCK, pmod.ENV_PLUGINS):
        monkeypatch.delenv(var, raising=False)
    pmod.get_plugin_manager.cache_clear()
    cli.unload_plugin_commands()
    yield
    pmod.get_plugin_manager.cache_clear()
    cli.unload_plugin_commands()


def test_every_malformed_file_has_an_expectation():
    assert sorted(p.name for p in BAD.glob("*.py")) == sorted(MALFORMED)
    assert len(MALFORMED) >= 10


@pytest.mark.parametrize("name", sorted(MALFORMED))
def test_malformed_plugin_exits_2_with_one_line_and_leaves_nothing_running(name, capsys):
    threads, clients = threading.active_count(), _pybullet_clients()
    rc = main(["wrap", str(BAD / name), "--task", "flip", "--trials", "1", "--max-seconds",
               "0.2", "--deadline", "0.3"])
    out = capsys.readouterr()
    err = out.err.strip().splitlines()
    assert rc == 2, out
    assert len(err) == 1, err
    assert err[0].startswith(f"fp-adapter: error: plug-in {BAD / name} [")
    assert re.search(MALFORMED[name], err[0]), err[0]
    assert "Traceback" not in out.err and out.out.strip() == ""
    for th in threading.enumerate():  # an abandoned first inference ends on its own (a daemon)
        if th.name == "fp-validate-first-inference":
            assert name == "too_slow.py" and th.daemon
            th.join(5.0)
    assert threading.active_count() == threads, "a thread was left running"
    assert _pybullet_clients() == clients, "a simulator was left connected"


def test_subprocess_exit_code_and_debug_traceback():
    env = {**os.environ, pmod.ENV_DISABLE_AUTOLOAD: "1"}
    cmd = [sys.executable, "-m", "fp_adapter", "wrap", str(BAD / "nan_output.py"),
           "--max-seconds", "0.2"]
    r = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=120)
    assert r.returncode == 2 and "Traceback" not in r.stderr
    assert r.stderr.strip().splitlines()[-1].startswith("fp-adapter: error: plug-in ")
    r = subprocess.run([*cmd[:3], "--debug", *cmd[3:]], capture_output=True, text=True, env=env,
                       timeout=120)
    assert r.returncode != 0 and "Traceback" in r.stderr and "PluginError" in r.stderr


def test_missing_local_checkpoint_and_method_mismatch_are_clear(capsys):
    assert main(["wrap", str(HOLD), "--local", "ckpt/local"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "ckpt/local: no such checkpoint directory" in err[0], err
    assert main(["wrap", str(HOLD), "--method", "force-policy"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "method force-policy needs --local CKPT" in err[0], err


def test_missing_file_and_unknown_task_or_backend(capsys):
    assert main(["wrap", "no/such/policy.py"]) == 2
    assert "plug-in file no/such/policy.py does not exist" in capsys.readouterr().err
    assert main(["wrap", str(HOLD), "--task", "juggle"]) == 2
    assert "unknown task 'juggle'; tasks are " in capsys.readouterr().err
    assert main(["wrap", str(HOLD), "--backend", "mujoco"]) == 2
    assert "unknown backend 'mujoco'; backends are pybullet, sapien" in capsys.readouterr().err
    assert main(["wrap", str(HOLD), "--option", "novalue"]) == 2
    assert "--option 'novalue': expected KEY=VALUE" in capsys.readouterr().err
    assert main(["wrap"]) == 2
    assert "give a policy FILE, or --policy NAME" in capsys.readouterr().err


def test_two_candidates_run_when_one_is_chosen(capsys):
    rc = main(["wrap", str(BAD / "two_candidates.py"), "--policy", "down", "--max-seconds", "0.5",
               "--latency", "0.05", "--json"])
    assert rc == 0
    res = json.loads(capsys.readouterr().out)
    assert res["policy"] == "down" and res["validation"]["waypoints"] == 5


def _scripted_flip(trials: int, *extra: str) -> dict:
    import io
    from contextlib import redirect_stdout

    buf = io.StringIO()
    with redirect_stdout(buf):
        rc = main(["wrap", str(ROOT / "plugins" / "scripted_global.py"), "--task", "flip",
                   "--trials", str(trials), "--latency", "0.1", "--json", *extra])
    assert rc == 0
    return json.loads(buf.getvalue())


def test_scripted_stand_in_end_to_end_on_flip_pushes():
    """The figure: `fp-adapter wrap plugins/scripted_global.py --task flip --trials 2` (with a
    fixed 0.1 s inference latency, so that the result does not depend on the machine)."""
    clients = _pybullet_clients()
    res = _scripted_flip(2)
    assert _pybullet_clients() == clients
    assert set(res) == json_keys(res), "the keys of the typed result, no more, no fewer"
    for key in ("pushed_distance_cm", "max_tilt_deg", "stage_names", "ci95", "validation",
                "phi_source", "seed_warning", "free_space_engagements", "controller_limits",
                "router", "contact_gate_n", "policy_stops", "workers"):
        assert key in res, key
    assert res["task"] == "push-and-flip" and res["method"] == "global+scheduler"
    assert res["privileged"] is True and res["policy"] == "scripted-privileged"
    assert res["trials"] == 2 and [t["seed"] for t in res["per_trial"]] == [20000, 20001]
    assert res["seed_warning"] is None and res["local_inference_errors"] == 0
    assert res["stages"]["push"] == 1.0, "the push stage succeeds with the privileged stand-in"
    # seed 20000 flips, 20001 does not (a fixed latency: the same on every machine), as in the
    # documented eval row docs/results/push-and-flip__pybullet__global+scheduler__scripted-
    # privileged.json: wrap seeds its trials as eval does
    assert [t["stages"]["flip"] for t in res["per_trial"]] == [1.0, 0.0]
    assert res["stages"]["flip"] == res["final"] == 0.5
    assert res["pushed_distance_cm"] < 5.0 and res["max_contact_force_n"] > 2.0
    assert res["validation"]["phi_derived"] is True and res["validation"]["waypoints"] == 10
    assert "position control" in res["note"]
    assert all(t["sim_s"] <= 18.0 + 1e-6 for t in res["per_trial"])


def _doc_blocks() -> dict[str, str]:
    text = (ROOT / "docs" / "writing-a-global-policy-plugin.md").read_text()
    blocks = re.findall(r"```python\n# file: (\S+)\n(.*?)```", text, flags=re.S)
    return dict(blocks)


def test_the_documented_examples_run_as_written(tmp_path, capsys):
    blocks = _doc_blocks()
    assert "my_policy.py" in blocks and len(blocks) >= 3
    for fname, code in blocks.items():
        f = tmp_path / fname
        f.write_text(code)
        rc = main(["wrap", str(f), "--task", "flip", "--max-seconds", "2", "--latency", "0.05",
                   "--json"])
        out = capsys.readouterr()
        assert rc == 0, (fname, out.err)
        res = json.loads(out.out)
        assert res["method"] == "global+scheduler" and res["faults"] == 0, (fname, res)
        if fname == "my_policy.py":
            tr = res["per_trial"][0]
            assert res["validation"]["phi_derived"] is True
            assert tr["scheduler"]["global_applied"] >= 3, "chunks kept coming"
    assert main(["wrap", str(tmp_path / "my_policy.py"), "--save-plugin",
                 str(tmp_path / "pkg")]) == 0


def test_save_plugin_writes_an_installable_package(tmp_path, capsys, monkeypatch):
    dest = tmp_path / "scripted_pkg"
    rc = main(["wrap", str(ROOT / "plugins" / "scripted_global.py"), "--save-plugin", str(dest),
               "--json"])
    assert rc == 0
    res = json.loads(capsys.readouterr().out)
    assert res["package"] == str(dest) and res["install"] == f"pip install {dest}"
    tomllib = pytest.importorskip("tomllib")  # Python >= 3.11
    meta = tomllib.loads((dest / "pyproject.toml").read_text())
    eps = meta["project"]["entry-points"]["fp_adapter"]
    assert eps == {"scripted_global": "fp_adapter_plugin_scripted_global.policy"}
    assert meta["project"]["name"] == "fp-adapter-plugin-scripted-global"
    assert meta["project"]["version"] == "0.1.0" and "fp-adapter" in meta["project"]["dependencies"]
    assert (dest / "fp_adapter_plugin_scripted_global" / "policy.py").read_text() == \
        (ROOT / "plugins" / "scripted_global.py").read_text()
    # "Install" it the way pip lays it out (package + dist-info with the entry points) and run it.
    site = tmp_path / "site"
    site.mkdir()
    (site / "fp_adapter_plugin_scripted_global").symlink_to(dest / "fp_adapter_plugin_scripted_global")
    di = site / "fp_adapter_plugin_scripted_global-0.1.0.dist-info"
    di.mkdir()
    (di / "METADATA").write_text("Metadata-Version: 2.1\nName: fp-adapter-plugin-scripted-global\n"
                                 "Version: 0.1.0\n")
    (di / "entry_points.txt").write_text(
        "[fp_adapter]\n" + "".join(f"{k} = {v}\n" for k, v in eps.items()))
    monkeypatch.syspath_prepend(str(site))
    try:
        assert main(["plugins", "--json"]) == 0
        rows = {p["name"]: p for p in json.loads(capsys.readouterr().out)["plugins"]}
        assert rows["scripted_global"]["origin"] == "entry point"
        assert main(["wrap", "--policy", "scripted-privileged", "--max-seconds", "0.5",
                     "--latency", "0.1", "--json"]) == 0
        assert json.loads(capsys.readouterr().out)["privileged"] is True
    finally:
        for m in [m for m in sys.modules if m.startswith("fp_adapter_plugin_scripted")]:
            del sys.modules[m]
    # An object-only file gets a generated registering package; a non-empty target is refused.
    obj = tmp_path / "obj_pkg"
    assert main(["wrap", str(HOLD), "--save-plugin", str(obj)]) == 0
    init = (obj / "fp_adapter_plugin_hold" / "__init__.py").read_text()
    assert "register_module_policies(_policy, register, name='policy')" in init
    capsys.readouterr()
    assert main(["wrap", str(HOLD), "--save-plugin", str(obj)]) == 2
    assert "exists and is not an empty directory" in capsys.readouterr().err


@pytest.mark.slow
def test_saved_package_installs_with_pip(tmp_path):
    """A real `pip install` of a package written by --save-plugin (no network: no deps, no
    build isolation), then `fp-adapter plugins` in a subprocess sees its entry point."""
    dest = tmp_path / "pkg"
    assert main(["wrap", str(HOLD), "--save-plugin", str(dest)]) == 0
    target = tmp_path / "site"
    r = subprocess.run([sys.executable, "-m", "pip", "install", "--no-deps",
                        "--no-build-isolation", "--target", str(target), str(dest)],
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    env = {**os.environ, "PYTHONPATH": str(target)}
    r = subprocess.run([sys.executable, "-m", "fp_adapter", "plugins", "--json"],
                       capture_output=True, text=True, env=env, timeout=120)
    rows = {p["name"]: p for p in json.loads(r.stdout)["plugins"]}
    assert rows["hold"]["origin"] == "entry point" and rows["hold"]["version"] == "0.1.0"
    assert "policy" in json.loads(r.stdout)["registered"]["global_policies"]
