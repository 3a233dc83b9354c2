"""Press 15 N on a (tilted) compliant surface in force mode, then slide 10 cm in 2 s.

The hybrid force-position controller runs at 1 kHz on pinocchio dynamics; the backend is PyBullet
or SAPIEN. The force-control frame has its z axis along the pushing direction (into the surface,
the paper's interaction-frame convention), force control on that axis only, motion control on the
other five.

    python examples/press_and_slide.py --backend pybullet --tilt-deg 15 --json
    python examples/press_and_slide.py --backend sapien --plot press.png

Phases: settle (0.3 s) -> approach and press in force mode (until the force has settled within
0.5 N for 0.2 s) -> slide 10 cm along the surface on a minimum-jerk profile in 2 s -> hold 0.3 s.
Figures (reported for the slide phase): ``force_rms_n`` / ``force_max_err_n``, the normal-force
error; ``position_rms_mm`` / ``position_max_mm``, the TCP error in the surface plane against the
commanded path; ``rtf``, simulated over wall-clock time.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path

import numpy as np

# this checkout's fp_adapter first; sims/ imports as fp_adapter_sims once installed (make install)
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from fp_adapter.runtime.controller_types import MotionForceCommand
from fp_adapter.runtime.hybrid_controller import HybridForcePositionController  # noqa: E402
from fp_adapter.runtime.robot_model import RobotModel  # noqa: E402
from fp_adapter.spatial import frame_with_z, matrix_to_quat  # noqa: E402
from fp_adapter_sims.scenes import make_backend, press_surface  # noqa: E402

FORCE_AXIS_Z = (False, False, True, False, False, False)


def min_jerk(s: float) -> tuple[float, float]:
    """Position and d/ds of the minimum-jerk profile on s in [0, 1]."""
    s = min(max(s, 0.0), 1.0)
    return 10 * s**3 - 15 * s**4 + 6 * s**5, 30 * s**2 - 60 * s**3 + 30 * s**4


def run(backend: str = "pybullet", tilt_deg: float = 0.0, force_n: float = 15.0,
        slide_m: float = 0.10, slide_s: float = 2.0, stiffness: float = 3e4,
        friction: float = 0.3, ft_noise: float = 0.05, seed: int = 0) -> dict:
    """Run the experiment and return its figures (and the 1 kHz log under ``"_log"``)."""
    be = make_backend(backend, ft_noise=(ft_noise, ft_noise * 0.02), seed=seed)
    center = np.array([0.55, 0.0, 0.10])
    spec, normal, along = press_surface(center=center, tilt_deg=tilt_deg, stiffness=stiffness,
                                        friction=friction)
    be.add_object(spec)
    model = RobotModel(be.urdf, *be.tool.tcp_in_flange())
    ctl = HybridForcePositionController(model)
    R_push = frame_with_z(-normal, along)  # z pushes into the surface, x along the slide
    quat = matrix_to_quat(R_push)
    start = center - 0.5 * slide_m * along + 0.03 * normal  # 3 cm above the surface
    st = be.reset(model.ik(start, R_push, np.array(be.config.q0)))
    log: list[tuple] = []

    def command(p: np.ndarray, v: np.ndarray, push: bool) -> MotionForceCommand:
        return MotionForceCommand(
            pose=np.concatenate([p, quat]), twist=np.concatenate([v, np.zeros(3)]),
            wrench=[0, 0, force_n if push else 0.0, 0, 0, 0], force_frame=quat,
            force_axes=FORCE_AXIS_Z if push else (False,) * 6, max_force_axis_speed=(0.03, 0.5))

    def tick(phase: int, target: np.ndarray) -> float:
        nonlocal st
        st = be.read()
        tau = ctl.compute(st.t, st.q, st.dq, st.wrench)
        be.step(tau)
        f_n = -float(st.wrench[:3] @ normal)
        log.append((st.t, phase, f_n, *model.p, *target))
        return f_n

    wall0 = time.perf_counter()
    ctl.set_command(command(start, np.zeros(3), push=False))
    for _ in range(300):
        tick(0, start)
    ctl.set_command(command(start, np.zeros(3), push=True))
    settled, t_press = 0, be.t
    while settled < 200 and be.t - t_press < 3.0:
        settled = settled + 1 if abs(tick(1, start) - force_n) < 0.5 else 0
    approach_s = be.t - t_press
    p_contact = model.p.copy()
    # Slide from where the TCP touched down; the normal coordinate is force-controlled anyway.
    n_slide = int(round(slide_s / be.dt))
    for k in range(n_slide + 300):
        s, ds = min_jerk((k + 1) * be.dt / slide_s)
        target = p_contact + slide_m * s * along
        ctl.set_command(command(target, slide_m * ds / slide_s * along, push=True))
        tick(2 if k < n_slide else 3, target)
    wall = time.perf_counter() - wall0
    be.close()

    L = np.array(log)
    slide = L[:, 1] == 2
    f_err = L[slide, 2] - force_n
    e = L[slide, 3:6] - L[slide, 6:9]
    e_plane = e - np.outer(e @ normal, normal)
    e_norm = np.linalg.norm(e_plane, axis=1)
    return {
        "backend": backend,
        "tilt_deg": tilt_deg,
        "force_n": force_n,
        "contact_stiffness_n_per_m": stiffness,
        "friction": friction,
        "ft_noise_n": ft_noise,
        "approach_s": round(approach_s, 3),
        "touchdown_peak_n": round(float(L[L[:, 1] == 1, 2].max()), 3),
        "force_rms_n": round(float(np.sqrt(np.mean(f_err**2))), 4),
        "force_max_err_n": round(float(np.abs(f_err).max()), 4),
        "position_rms_mm": round(float(1e3 * np.sqrt(np.mean(e_norm**2))), 4),
        "position_max_mm": round(float(1e3 * e_norm.max()), 4),
        "slide_distance_mm": round(float(1e3 * (L[slide, 3:6][-1] - L[slide, 3:6][0]) @ along), 2),
        "faults": 0 if ctl.fault is None else 1,
        "rejected_commands": ctl.rejected,
        "sim_s": round(be.t, 3),
        "wall_s": round(wall, 3),
        "rtf": round(be.t / wall, 3),
        "_log": L,
    }


def plot(result: dict, path: str) -> None:
    """Save normal force and in-plane tracking error over time as a PNG."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    L = result["_log"]
    fig, (a, b) = plt.subplots(2, 1, figsize=(8, 5), sharex=True)
    a.plot(L[:, 0], L[:, 2], lw=0.8, label="normal force")
    a.axhline(result["force_n"], color="k", ls="--", lw=0.8, label="reference")
    a.set_ylabel("N")
    a.legend(loc="lower right")
    err = 1e3 * np.linalg.norm(L[:, 3:6] - L[:, 6:9], axis=1)
    b.plot(L[:, 0], err, lw=0.8, color="C1")
    b.set_ylabel("|p - p_target| (mm)")
    b.set_xlabel("time (s)")
    for ax in (a, b):
        for ph in (1, 2, 3):
            ts = L[L[:, 1] == ph, 0]
            if len(ts):
                ax.axvline(ts[0], color="0.7", lw=0.6)
    a.set_title(f"press and slide: {result['backend']}, tilt {result['tilt_deg']} deg")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--backend", choices=["pybullet", "sapien"], default="pybullet")
    ap.add_argument("--tilt-deg", type=float, default=0.0)
    ap.add_argument("--force", type=float, default=15.0, help="normal force, N")
    ap.add_argument("--stiffness", type=float, default=3e4, help="contact stiffness, N/m")
    ap.add_argument("--friction", type=float, default=0.3)
    ap.add_argument("--ft-noise", type=float, default=0.05, help="F/T noise std, N")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--plot", metavar="PNG", help="save force / tracking plot")
    ap.add_argument("--json", action="store_true", help="print one JSON object")
    args = ap.parse_args(argv)
    if not math.isfinite(args.tilt_deg) or abs(args.tilt_deg) > 30:
        ap.error(f"--tilt-deg {args.tilt_deg}: must be within +-30 degrees")
    res = run(args.backend, args.tilt_deg, args.force, stiffness=args.stiffness,
              friction=args.friction, ft_noise=args.ft_noise, seed=args.seed)
    if args.plot:
        plot(res, args.plot)
    out = {k: v for k, v in res.items() if not k.startswith("_")}
    if args.json:
        print(json.dumps(out))
    else:
        for k, v in out.items():
            print(f"{k:>28}: {v}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
