"""Run the reference trials on two checkouts and check that their results are the same, bit for bit.

Issue 12, item 7: a speed-up must not change what a seeded trial does. For each case this runs
``fp-adapter eval`` in checkout A and then in checkout B (back to back, so both see the same
machine load), compares every array of every saved trace with ``np.array_equal`` (shape and dtype
too) and every number of the result JSON except the timing fields, and prints simulated s / wall s
of each run (the trial loop's own ``wall_s``, and the process's CPU time in brackets)::

    python scripts/compare_trials.py --a /path/to/base/checkout --b . --out /tmp/cmp
    python scripts/compare_trials.py --a BASE --b . --out /tmp/cmp --case flip --repeat 2

Each checkout runs with its own ``.venv/bin/python`` (else this interpreter) and
``PYTHONPATH=<checkout>``. Exit status 1 when anything differs.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

CASES = {
    # the reference trial: force-policy on push-and-flip, vision-global + local policy
    "flip": ["--task", "flip", "--backend", "pybullet", "--policy", "vision-global", "--local",
             "plugins/checkpoints/local_force_push-and-flip", "--trials", "1", "--seed", "20000",
             "--latency", "0.1", "--local-latency", "0.005"],
    # the conventional pipeline (sequential execution, linear interpolation) on plug
    "plug": ["--task", "plug", "--backend", "pybullet", "--policy", "scripted-privileged",
             "--method", "global", "--trials", "1", "--seed", "20000", "--latency", "0.1"],
}
#: Result keys that measure the machine, not the trial (wall time of the loop and of calls) or
#: name where the run happened.
TIMING_KEYS = {"wall_s", "inference_s_mean", "local_latency_ms", "inference_s"}
PATH_KEYS = {"plugin", "command"}


def run_case(repo: Path, case: str, out: Path, extra: tuple[str, ...] = ()) -> tuple[dict, float]:
    """Run ``case`` in ``repo`` writing to ``out``; returns the result JSON and the child's CPU
    seconds (user + system)."""
    py = repo / ".venv" / "bin" / "python"
    exe = str(py) if py.exists() else sys.executable
    env = {**os.environ, "PYTHONPATH": str(repo)}
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    proc = subprocess.run([exe, "-m", "fp_adapter", "eval", *CASES[case], *extra, "--json",
                           "--out", str(out)], cwd=repo, env=env, capture_output=True, text=True)
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    if proc.returncode != 0:
        raise SystemExit(f"{repo}: eval {case} failed ({proc.returncode}):\n{proc.stderr[-3000:]}")
    files = sorted(out.glob("*.json"))
    if len(files) != 1:
        raise SystemExit(f"{out}: expected one result JSON, found {[f.name for f in files]}")
    cpu = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
    return json.loads(files[0].read_text()), cpu


def diff_json(a, b, path: str = "") -> list[str]:
    """Differences between two result objects, timing and path fields left out."""
    if isinstance(a, dict) and isinstance(b, dict):
        out = []
        for k in sorted(set(a) | set(b)):
            if k in TIMING_KEYS or k in PATH_KEYS:
                continue
            if k not in a or k not in b:
                out.append(f"{path}/{k}: only in {'b' if k not in a else 'a'}")
                continue
            out += diff_json(a[k], b[k], f"{path}/{k}")
        return out
    if isinstance(a, list) and isinstance(b, list):
        if len(a) != len(b):
            return [f"{path}: lengths {len(a)} != {len(b)}"]
        return [d for i, (x, y) in enumerate(zip(a, b, strict=True))
                for d in diff_json(x, y, f"{path}[{i}]")]
    return [] if a == b and type(a) is type(b) else [f"{path}: {a!r} != {b!r}"]


def diff_traces(out_a: Path, out_b: Path) -> tuple[list[str], int]:
    """Array-by-array differences of the traces under two output directories; and how many
    arrays were compared."""
    fa = sorted(p.relative_to(out_a) for p in out_a.glob("traces/*/*.npz"))
    fb = sorted(p.relative_to(out_b) for p in out_b.glob("traces/*/*.npz"))
    if fa != fb or not fa:
        return [f"trace files differ or are missing: {fa} vs {fb}"], 0
    out, n = [], 0
    for rel in fa:
        with np.load(out_a / rel) as za, np.load(out_b / rel) as zb:
            if set(za.files) != set(zb.files):
                out.append(f"{rel}: arrays {sorted(za.files)} vs {sorted(zb.files)}")
                continue
            for k in za.files:
                x, y = za[k], zb[k]
                n += 1
                if x.shape != y.shape or x.dtype != y.dtype or not np.array_equal(x, y):
                    bad = "" if x.shape != y.shape else f", {int(np.sum(x != y))} values differ"
                    out.append(f"{rel}:{k}: {x.dtype}{x.shape} vs {y.dtype}{y.shape}{bad}")
    return out, n


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--a", required=True, type=Path, help="checkout A (e.g. the base commit)")
    ap.add_argument("--b", required=True, type=Path, help="checkout B (e.g. the new version)")
    ap.add_argument("--out", required=True, type=Path, help="fresh directory for the runs")
    ap.add_argument("--case", action="append", choices=sorted(CASES),
                    help="which reference trial(s); default: all")
    ap.add_argument("--repeat", type=int, default=1, help="runs of each checkout (A, B, A, B...)")
    ap.add_argument("--no-warmup", action="store_true",
                    help="skip the short untimed run per checkout that fills numba's cache "
                         "(a kernel whose source changed compiles on its first call)")
    args = ap.parse_args(argv)
    ok = True
    for case in args.case or sorted(CASES):
        if not args.no_warmup:
            for label, repo in (("a", args.a), ("b", args.b)):
                run_case(repo.resolve(), case, args.out / case / f"warmup_{label}",
                         ("--max-seconds", "0.2"))
        runs: dict[str, list] = {"a": [], "b": []}
        for r in range(args.repeat):
            for label, repo in (("a", args.a), ("b", args.b)):
                out = args.out / case / f"{label}{r}"
                if out.exists():
                    raise SystemExit(f"{out} exists: give a fresh --out")
                t0 = time.perf_counter()
                res, cpu = run_case(repo.resolve(), case, out)
                runs[label].append((out, res, cpu, time.perf_counter() - t0))
        ref_out, ref = runs["a"][0][0], runs["a"][0][1]
        print(f"== {case}")
        for label in ("a", "b"):
            for out, res, cpu, proc_s in runs[label]:
                sim = res["sim_s"]
                print(f"  {label} {out.name}: sim {sim:.3f} s, trial wall {res['wall_s']:.2f} s "
                      f"-> {sim / res['wall_s']:.3f}x real time (process: {proc_s:.1f} s wall, "
                      f"{cpu:.1f} s CPU)")
                if out == ref_out:
                    continue
                dj = diff_json(ref, res)
                dt, n = diff_traces(ref_out, out)
                same = not dj and not dt
                ok &= same
                print(f"     vs {ref_out.parent.name}/{ref_out.name}: "
                      + ("identical" if same else "DIFFERENT")
                      + f" ({n} trace arrays, result JSON without timing fields)")
                for d in (dj + dt)[:20]:
                    print("       " + d)
        wa = [r[1]["wall_s"] for r in runs["a"]]
        wb = [r[1]["wall_s"] for r in runs["b"]]
        print(f"  trial wall time a/b: {sum(wa) / sum(wb):.2f}x (min a {min(wa):.2f} s, "
              f"min b {min(wb):.2f} s)")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
