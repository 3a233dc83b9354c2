"""``fp-adapter doctor``, ``plugins``, ``serve`` and the ``bench`` commands that need no simulator
(``bench controller`` and ``bench robot-loop`` are the simulator plug-in's:
``fp_adapter_sims.plugin``)."""

from __future__ import annotations

import json
import sys

import click

from fp_adapter.cli.group import _emit, bench, cli


@bench.command("dtw")
@click.option("--calls", type=click.IntRange(10, 10**5), default=100, show_default=True,
              help="Alignments per timing block.")
@click.option("--blocks", type=click.IntRange(1, 100), default=21, show_default=True,
              help="Blocks, alternating ours and dtaidistance; medians are reported.")
@click.option("--json", "as_json", is_flag=True, help="Print one JSON object.")
def bench_dtw_cmd(calls: int, blocks: int, as_json: bool) -> None:
    """DTW chunk alignment against dtaidistance's C DTW (20x100 and 50x50), side by side.

    Prints ours_us, dtaidistance_us (us per call, summed over the sizes) and ratio = ours /
    dtaidistance (median of paired blocks; goal <= 1.0); per size under keys suffixed .20x100
    and .50x50. Needs the [test] extra (dtaidistance).
    """
    from fp_adapter.evaluation.benchmarks import bench_dtw

    _emit(bench_dtw(calls=calls, blocks=blocks), as_json)


@bench.command("scheduler")
@click.option("--backend", type=click.Choice(["pybullet", "kinematic"]), default="pybullet",
              show_default=True, help="pybullet: the 1 kHz hybrid controller in PyBullet; "
                                      "kinematic: an ideal robot (fast).")
@click.option("--seed", type=int, default=0, show_default=True,
              help="Seed of the replay (latencies and chunk errors).")
@click.option("--duration", type=click.FloatRange(1.0, 120.0), default=None,
              help="Simulated seconds per mode [default: 10.6].")
@click.option("--no-ablations", is_flag=True, help="Run only the five main modes.")
@click.option("--json", "as_json", is_flag=True, help="Print one JSON object.")
def bench_scheduler_cmd(backend: str, seed: int, duration: float | None, no_ablations: bool,
                        as_json: bool) -> None:
    """One seeded replay (10 Hz chunks, 50-400 ms latency, inconsistent chunks) under each mode.

    Prints sparc.<mode>, jerk.<mode>, max_step_jump_mm.<mode> (and force jerk, path error,
    retreat, tick cost) for sequential, latest, temporal_ensemble, weighted_average and dtw,
    tick_overhead_ms_p99 (dtw, CPU time per control tick) and the goals met.
    """
    from fp_adapter.evaluation.benchmarks import bench_scheduler

    _emit(bench_scheduler(seed=seed, backend=backend, duration_s=duration,
                          ablations=not no_ablations), as_json)


@cli.command()
@click.option("--json", "as_json", is_flag=True, help="Print one JSON object.")
def doctor(as_json: bool) -> None:
    """Check the installation: versions, the headless cv2, SAPIEN's render device.

    Exits 1 when cv2 is not the headless build (see scripts/install.sh).
    """
    from fp_adapter.doctor import report

    rep = report()
    if as_json:
        click.echo(json.dumps(rep))
    else:
        for k, v in rep["versions"].items():
            click.echo(f"{k:>12}: {v}")
        c = rep["cv2"]
        click.echo(f"{'cv2':>12}: {c.get('version')} gui={c.get('gui')} ok={c['ok']}")
        r = rep["sapien_render"]
        click.echo(f"{'sapien gpu':>12}: {r['available']} {r.get('reason', '')}")
    if not rep["cv2"]["ok"]:
        sys.exit(1)


@cli.command("plugins")
@click.option("--json", "as_json", is_flag=True, help="Print one JSON object.")
def plugins_cmd(as_json: bool) -> None:
    """List every plug-in: origin (built-in, entry point, file), version and hooks; then what
    each registration hook provides (global policies, backends, tasks, robots) and the CLI
    commands plug-ins add.

    Entry points of the group "fp_adapter" and the files in FP_ADAPTER_PLUGINS load unless
    FP_ADAPTER_DISABLE_PLUGIN_AUTOLOAD=1; FP_ADAPTER_BLOCK_PLUGINS=a,b skips plug-ins by name.
    JSON keys: plugins (name, origin, version, source, path, distribution, hooks), registered
    (kind -> name -> {plugin, description}), commands.
    """
    from fp_adapter.plugins.manager import (
        REGISTER_HOOKS,
        get_plugin_manager,
        list_plugins,
        registrations,
    )

    pm = get_plugin_manager()
    cli._load_plugin_commands()
    plugs = list_plugins(pm)
    regs = {kind: {n: {"plugin": r.plugin, "description": r.description,
                       **({"privileged": bool(r.extra.get("privileged"))}
                          if kind == "global_policies" else {})}
                   for n, r in sorted(registrations(kind, pm).items())}
            for kind in REGISTER_HOOKS}
    plugin_cmds = sorted(cli.plugin_commands)
    if as_json:
        click.echo(json.dumps({"plugins": plugs, "registered": regs, "commands": plugin_cmds}))
        return
    for p in plugs:
        click.echo(f"{p['name']} ({p['origin']}, version {p['version'] or '-'}): {p['source']}")
        click.echo(f"    hooks: {', '.join(p['hooks']) or '-'}")
    for kind, entries in regs.items():
        click.echo(f"{kind}: " + (", ".join(f"{n} [{e['plugin']}]" for n, e in entries.items())
                                  or "-"))
    click.echo(f"plug-in commands: {', '.join(plugin_cmds) or '-'}")


@cli.command("serve")
@click.argument("policy")
@click.option("--policy-name", default=None, help="Which policy of the file, when it has several.")
@click.option("--option", "options", multiple=True, metavar="KEY=VALUE",
              help="Passed to the policy's factory; repeatable.")
@click.option("--task", default="push-and-flip", show_default=True,
              help="Task the policy's factory is told (PolicyContext.task).")
@click.option("--host", default="127.0.0.1", show_default=True)
@click.option("--port", type=click.IntRange(0, 65535), default=8000, show_default=True,
              help="0: any free port (printed).")
def serve_cmd(policy: str, policy_name: str | None, options: tuple[str, ...], task: str,
              host: str, port: int) -> None:
    """Serve POLICY (a plug-in file, an installed name or lerobot:PATH) over openpi's websocket
    protocol until interrupted; call it with --policy ws://HOST:PORT or openpi's client.
    Needs pip install 'fp-adapter[serve]'. Prints `serving ... on ws://HOST:PORT` on stderr."""
    from pathlib import Path

    from fp_adapter.evaluation.eval_runs import resolve_policy_file
    from fp_adapter.evaluation.rollout import resolve_task
    from fp_adapter.evaluation.wrap import find_policy, parse_options
    from fp_adapter.plugins.global_policy import PolicyContext
    from fp_adapter.plugins.manager import make_plugin_manager
    from fp_adapter.serving.serve import PolicyServer

    pm = make_plugin_manager()
    file, installed = resolve_policy_file(policy)
    cand, _, info = find_policy(file, policy_name if file else installed, pm)
    plugin_path = Path(info.path) if info is not None and info.path else None
    adapter = cand.build(PolicyContext(resolve_task(task, pm), "remote", parse_options(options),
                                       None, plugin_path, 0))
    server = PolicyServer(adapter, host, port)
    server.start()
    click.echo(f"serving {cand.describe()} on {server.uri} (Ctrl-C stops)", err=True)
    try:
        server.serve_forever()
    except KeyboardInterrupt:
        server.shutdown()


@bench.command("serve")
@click.option("--policy", "policy_file", default=None,
              help="Policy file to serve [default: one that holds the pose for 1 s].")
@click.option("--calls", type=click.IntRange(10, 10**6), default=500, show_default=True)
@click.option("--image-size", type=click.IntRange(16, 1024), default=128, show_default=True,
              help="Square images of the two cameras in each observation (px).")
@click.option("--json", "as_json", is_flag=True, help="Print one JSON object.")
def bench_serve_cmd(policy_file: str | None, calls: int, image_size: int,
                    as_json: bool) -> None:
    """Loopback round trip of the openpi protocol: `fp-adapter serve` in its own process,
    our client, CALLS inferences of one observation with two IMAGE_SIZE cameras. Prints
    p50_ms, p95_ms, mean_ms, message_bytes, calls."""
    from fp_adapter.serving.serve import bench_serve

    _emit(bench_serve(policy_file, calls=calls, image_size=image_size), as_json)
