"""The controller's safety figures: large pose-target jumps in free space, and a bad first F/T reading.

    python examples/target_jump.py --json            # every case, one JSON object per line
    python examples/target_jump.py --case jump_1m    # one case

Cases (PyBullet, the probe tool, no object: free space; the F/T reading carries its noise):

* ``jump_1m`` / ``jump_0.3m``: hold a tool-down pose for 0.3 s, then command in one step a pose 1 m
  (y from -0.5 to +0.5 m at x = 0.45 m, z = 0.30 m) or 0.3 m (y from 0 to 0.3 m at x = 0.55 m,
  z = 0.12 m) away, and run 3 s. Figures: ``peak_tcp_speed_m_s`` (norm of the TCP's linear
  velocity) against ``speed_limit_m_s`` (``ControllerLimits.max_speed[0]``),
  ``peak_joint_speed_ratio`` (max over joints and ticks of ``|dq_i| / velocity limit_i``, the
  URDF's), ``overshoot_mm`` (largest excursion beyond the target along the jump direction),
  ``saturated_ticks`` (ticks with a joint torque at its effort limit), ``settle_s`` (time from the
  jump after which the TCP stays within 1 mm of the target), ``fault`` (the latched fault's reason
  or null).
* ``nan_then_push``: the very first F/T reading is NaN (the controller latches a sensor fault and
  must still send gravity-compensating torque); ``clear_fault()``; 0.5 s of hold; then a 150 N
  push on the tool (through the engine, so the sensor measures it) for 0.1 s. Figures:
  ``first_tick_torque_finite``, ``first_tick_gravity_error_nm`` (|tau - h| on that tick),
  ``first_fault``, ``fault_after_push`` (must be the over-force fault), ``push_latch_ms`` (delay
  from the push onset to the latch).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

# this checkout's fp_adapter first; sims/ imports as fp_adapter_sims once installed (make install)
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from fp_adapter.runtime.controller_types import MotionForceCommand
from fp_adapter.runtime.hybrid_controller import HybridForcePositionController
from fp_adapter.runtime.robot_model import RobotModel  # noqa: E402
from fp_adapter.spatial import matrix_to_quat  # noqa: E402
from fp_adapter_sims.robot import HOME_Q  # noqa: E402
from fp_adapter_sims.scenes import make_backend  # noqa: E402

DOWN = np.diag([1.0, -1.0, -1.0])  # tool z pointing down, tool x along world x
JUMPS = {
    "jump_1m": ((0.45, -0.5, 0.30), (0.45, 0.5, 0.30)),
    "jump_0.3m": ((0.55, 0.0, 0.12), (0.55, 0.3, 0.12)),
}
CASES = (*JUMPS, "nan_then_push")


def _setup(start, seed: int = 0):
    be = make_backend("pybullet", seed=seed)
    model = RobotModel(be.urdf, *be.tool.tcp_in_flange())
    ctl = HybridForcePositionController(model)
    be.reset(model.ik(np.asarray(start, float), DOWN, HOME_Q))
    return be, model, ctl


def jump(start, goal, settle_s: float = 0.3, run_s: float = 3.0, seed: int = 0) -> dict:
    """Step the pose target from ``start`` to ``goal`` (m, world, tool down); the figures of the
    module docstring."""
    start, goal = np.asarray(start, float), np.asarray(goal, float)
    be, model, ctl = _setup(start, seed)
    q_lim = model.dq_max
    quat = matrix_to_quat(DOWN)
    ctl.set_command(MotionForceCommand(pose=np.concatenate([start, quat])))
    n0, n1 = int(round(settle_s / be.dt)), int(round(run_s / be.dt))
    rows = []
    for k in range(n0 + n1):
        if k == n0:
            ctl.set_command(MotionForceCommand(pose=np.concatenate([goal, quat])))
        st = be.read()
        tau = ctl.compute(st.t, st.q, st.dq, st.wrench)
        be.step(tau)
        if k >= n0:
            sat = bool(np.any(np.abs(tau) >= model.tau_max * (1.0 - 1e-9)))
            rows.append((st.t, *model.p, float(np.linalg.norm(model.J[:3] @ st.dq)),
                         float(np.max(np.abs(st.dq) / q_lim)), sat))
    be.close()
    L = np.array(rows, dtype=float)
    t, p = L[:, 0] - L[0, 0], L[:, 1:4]
    axis = (goal - start) / np.linalg.norm(goal - start)
    err = np.linalg.norm(p - goal, axis=1)
    outside = np.nonzero(err > 1e-3)[0]
    if not outside.size:
        settle: float | None = 0.0
    elif outside[-1] + 1 < len(t):
        settle = round(float(t[outside[-1] + 1]), 3)
    else:
        settle = None  # never settled within the run
    return {
        "jump_m": round(float(np.linalg.norm(goal - start)), 3),
        "peak_tcp_speed_m_s": round(float(L[:, 4].max()), 3),
        "speed_limit_m_s": ctl.s.limits.max_speed[0],
        "peak_joint_speed_ratio": round(float(L[:, 5].max()), 3),
        "overshoot_mm": round(float(max(0.0, ((p - goal) @ axis).max()) * 1e3), 2),
        "saturated_ticks": int(L[:, 6].sum()),
        "settle_s": settle,
        "final_error_mm": round(float(err[-1] * 1e3), 3),
        "fault": None if ctl.fault is None else ctl.fault.reason,
    }


def nan_then_push(push_n: float = 150.0, seed: int = 0) -> dict:
    """A NaN F/T reading on the first tick, ``clear_fault``, hold, then a ``push_n`` (N) push on the
    tool; the figures of the module docstring."""
    start = np.array([0.55, 0.0, 0.20])
    be, model, ctl = _setup(start, seed)
    ctl.set_command(MotionForceCommand(pose=np.concatenate([start, matrix_to_quat(DOWN)])))
    st = be.read()
    tau = ctl.compute(st.t, st.q, st.dq, np.full(6, np.nan))
    out = {"first_tick_torque_finite": bool(np.all(np.isfinite(tau))),
           "first_tick_gravity_error_nm": round(float(np.abs(tau - model.h).max()), 3),
           "first_fault": None if ctl.fault is None else ctl.fault.reason}
    be.step(tau)
    ctl.clear_fault()
    latch_ms = None
    for k in range(800):
        st = be.read()
        tau = ctl.compute(st.t, st.q, st.dq, st.wrench)
        if k >= 500 and ctl.fault is not None and latch_ms is None:
            latch_ms = k - 500
        if 500 <= k < 600:
            be.apply_external_force(np.array([0.0, 0.0, push_n]), model.p.copy())
        be.step(tau)
    be.close()
    out.update({"fault_after_push": None if ctl.fault is None else ctl.fault.reason,
                "push_latch_ms": latch_ms})
    return out


def run_case(name: str) -> dict:
    """One case of :data:`CASES` by name, its figures with ``"case"`` first."""
    if name in JUMPS:
        return {"case": name, **jump(*JUMPS[name])}
    if name == "nan_then_push":
        return {"case": name, **nan_then_push()}
    raise ValueError(f"unknown case {name!r}; cases are {list(CASES)}")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--case", choices=CASES, action="append", help="default: every case")
    ap.add_argument("--json", action="store_true", help="one JSON object per case")
    args = ap.parse_args(argv)
    for name in args.case or CASES:
        res = run_case(name)
        if args.json:
            print(json.dumps(res), flush=True)
        else:
            print(" ".join(f"{k}={v}" for k, v in res.items()), flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
