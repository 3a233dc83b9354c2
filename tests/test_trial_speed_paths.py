"""The second round of trial speed-ups (issue 12, item 7): each fast path gives the *same bits* as
the readable code it stands beside or replaced, on random and edge-case inputs.

The rule they follow: element-wise arithmetic may move between numpy and Python floats, or from
a Python loop to whole arrays, because IEEE operations round the same either way; every dot
product, norm and matrix product stays the same numpy call on the same rows (BLAS kernels sum in
their own order). Per row dots go through ``np.matmul`` on stacked (1, K) @ (K, 1) rows, which
calls the same dot routine as ``a[i] @ b[i]``. The end-to-end check (a seeded trial with these
paths against one with the readable ones) is the slow test at the end; the comparison of two
checkouts' traces is ``scripts/compare_trials.py``.
"""

from __future__ import annotations

import math
import sys

import numpy as np
import pytest
import torch

from fp_adapter import spatial
from fp_adapter.runtime import action_chunk, planning, policies
from fp_adapter.runtime.controller_types import CommandRejected, MotionForceCommand, _vec
from fp_adapter.runtime.hybrid_controller import HybridForcePositionController
from fp_adapter.runtime.robot_model import RobotModel
from fp_adapter_sims.scenes import make_backend


def _same(a, b) -> bool:
    a, b = np.asarray(a), np.asarray(b)
    return a.shape == b.shape and a.dtype == b.dtype and a.tobytes() == b.tobytes()


def _rotations(rng, n: int) -> np.ndarray:
    """Random rotations plus ones near pi about each axis (every branch of Shepperd's method)."""
    R = [spatial.quat_to_matrix(q) for q in rng.normal(size=(n, 4))]
    for axis in np.eye(3):
        for ang in (math.pi, math.pi - 1e-7, math.pi - 0.3, 2.5):
            R.append(spatial.rotvec_to_matrix(axis * ang))
            R.append(spatial.rotvec_to_matrix((axis + 1e-3 * rng.normal(size=3)) * ang))
    return np.array(R)


# -- the readable versions (before this round) --------------------------------------------------
def ref_vec(name, value, n):
    try:
        a = np.array(value, dtype=float).reshape(-1)
    except (TypeError, ValueError) as exc:
        raise CommandRejected(f"{name}: not numeric ({value!r})") from exc
    if a.shape != (n,):
        raise CommandRejected(f"{name}: expected {n} values, got shape {np.shape(value)}")
    if not np.all(np.isfinite(a)):
        raise CommandRejected(f"{name}: non-finite value in {a.tolist()}")
    a.setflags(write=False)
    return a


def ref_continuous_signs(q):
    for i in range(1, q.shape[0]):
        if q[i] @ q[i - 1] < 0.0:
            q[i] = -q[i]
    return q


def ref_hermite(t, x, tq):
    n = t.shape[0]
    if n == 1:
        return np.repeat(x, tq.shape[0], axis=0)
    h = np.diff(t)[:, None]
    d = np.diff(x, axis=0) / h
    m = np.empty_like(x)
    m[0], m[-1] = d[0], d[-1]
    if x.shape[0] > 2:
        dl, dr = d[:-1], d[1:]
        hl, hr = h[:-1], h[1:]
        w1, w2 = 2 * hr + hl, hr + 2 * hl
        same = dl * dr > 0
        with np.errstate(divide="ignore", invalid="ignore"):
            hm = (w1 + w2) / (w1 / dl + w2 / dr)
        m[1:-1] = np.where(same, hm, 0.0)
    i = np.clip(np.searchsorted(t, tq, side="right") - 1, 0, n - 2)
    hh = t[i + 1] - t[i]
    s = np.clip((tq - t[i]) / hh, 0.0, 1.0)[:, None]
    hh = hh[:, None]
    h00 = 2 * s**3 - 3 * s**2 + 1
    h10 = s**3 - 2 * s**2 + s
    h01 = -2 * s**3 + 3 * s**2
    h11 = s**3 - s**2
    return h00 * x[i] + h10 * hh * m[i] + h01 * x[i + 1] + h11 * hh * m[i + 1]


def ref_matrices_to_quats(R):
    q = np.empty((R.shape[0], 4))
    tr = np.trace(R, axis1=1, axis2=2)
    ok = tr > -0.9
    s = 2.0 * np.sqrt(np.maximum(tr[ok] + 1.0, 1e-12))
    Ro = R[ok]
    q[ok] = np.stack([0.25 * s, (Ro[:, 2, 1] - Ro[:, 1, 2]) / s, (Ro[:, 0, 2] - Ro[:, 2, 0]) / s,
                      (Ro[:, 1, 0] - Ro[:, 0, 1]) / s], axis=1)
    for i in np.nonzero(~ok)[0]:
        q[i] = spatial.matrix_to_quat(R[i])
    return ref_continuous_signs(q)


def ref_noisy(be, wrench):
    sf, sm = be.config.ft_noise
    if sf == 0.0 and sm == 0.0:
        return wrench
    n = be._rng.standard_normal(6)
    n[:3] *= sf
    n[3:] *= sm
    return wrench + n


# -- spatial --------------------------------------------------------------------------------------
def test_row_helpers_are_bitwise_the_per_row_loops():
    rng = np.random.default_rng(21)
    for n in (1, 2, 3, 17, 101):
        big = rng.normal(size=(n, 7)) * rng.choice([1e-3, 1.0, 1e3], (n, 1))
        q = big[:, 3:]  # strided rows, as in a pose array
        assert _same(spatial.row_dots(q[1:], q[:-1]),
                     np.array([q[i] @ q[i - 1] for i in range(1, n)]).reshape(-1))
        assert _same(spatial.continuous_signs(q.copy()), ref_continuous_signs(q.copy()))
        view = big.copy()
        spatial.continuous_signs(view[:, 3:])  # in place, through a view
        assert _same(view[:, 3:], ref_continuous_signs(q.copy())) and _same(view[:, :3], big[:, :3])
        assert _same(spatial.unit_quats(q), np.array([spatial.quat_normalize(r) for r in q]))
        assert _same(spatial.quat_to_matrix_rows(q),
                     np.array([spatial.quat_to_matrix(r) for r in q]))
        a = rng.normal(size=4)
        assert _same(spatial.quat_multiply_rows(a, q),
                     np.array([spatial.quat_multiply(a, r) for r in q]))
    R = _rotations(rng, 500)
    assert _same(spatial.matrix_to_quat_rows(R), np.array([spatial.matrix_to_quat(r) for r in R]))
    with pytest.raises(ValueError, match="invalid quaternion"):
        spatial.unit_quats(np.array([[1.0, 0, 0, 0], [0.0, 0, 0, 0]]))


def test_quaternion_helpers_read_views_in_their_logical_order():
    """The Python-float normalisation takes the components in index order and the norm as
    ``np.linalg.norm`` does, also for views with negative or non-unit strides."""
    rng = np.random.default_rng(8)
    for _ in range(200):
        big = rng.normal(size=12)
        for q in (big[:4], big[3::-1], big[::3], big[11:3:-2]):
            ref = q / np.linalg.norm(q)
            ref = -ref if ref[0] < 0.0 else ref
            assert _same(spatial.quat_normalize(q), ref)
            w, x, y, z = ref.tolist()
            assert _same(spatial.quat_to_matrix(q), np.array([
                [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]]))


def test_continuous_signs_keeps_zero_and_nan_dots_as_the_loop_does():
    q = np.array([[1.0, 0, 0, 0], [0.0, 1, 0, 0], [-0.0, -1, 0, 0], [np.nan, 0, 0, 0],
                  [-1.0, 0, 0, 0], [-1.0, 0, 0, 0]])
    assert _same(spatial.continuous_signs(q.copy()), ref_continuous_signs(q.copy()))


def test_planner_exp_and_jacobian_are_bitwise_the_pair():
    rng = np.random.default_rng(5)
    vs = list(rng.normal(size=(3000, 3)) * rng.choice([1e-9, 1e-6, 1e-4, 1e-2, 1.0], (3000, 1)))
    vs += [np.zeros(3), np.full(3, 1e-12), np.array([1e-8, 0, 0]), np.array([0, 1e-5, 0])]
    for v in vs:
        R, J = planning._exp_and_right_jacobian(v)
        assert _same(R, spatial.rotvec_to_matrix(v)) and _same(J, planning.right_jacobian(v))


# -- action chunks --------------------------------------------------------------------------------
def test_hermite_and_chunk_helpers_are_bitwise_the_readable_versions():
    rng = np.random.default_rng(9)
    for n in (1, 2, 3, 16, 40):
        t = np.cumsum(rng.uniform(0.005, 0.03, n)) + 3.0
        tq = np.linspace(t[0] - 0.01, t[-1] + 0.01, 25)
        x = np.cumsum(rng.normal(size=(n, 3)), axis=0)
        x[n // 2:] = x[n // 2]  # a plateau: zero tangents
        interp = action_chunk._Hermite(t, tq)
        assert _same(interp(x), ref_hermite(t, x, tq))
        assert _same(interp(2 * x), ref_hermite(t, 2 * x, tq))  # one instance, several arrays
    R = _rotations(rng, 300)
    assert _same(action_chunk.matrices_to_quats(R), ref_matrices_to_quats(R))
    assert _same(action_chunk.matrices_to_quats(R[:1]), ref_matrices_to_quats(R[:1]))


def test_validate_chunk_sign_continuity_is_the_loop():
    rng = np.random.default_rng(13)
    t = np.arange(20) * 0.02
    q = rng.normal(size=(20, 4))
    q *= rng.uniform(0.95, 1.05, (20, 1)) / np.linalg.norm(q, axis=1)[:, None]
    poses = np.concatenate([rng.uniform(0.2, 0.5, (20, 3)), q], axis=1)
    chunk = action_chunk.validate_chunk(action_chunk.ActionChunk(t=t, poses=poses, t_obs=0.0))
    ref = q / np.linalg.norm(q, axis=1)[:, None]
    assert _same(chunk.poses[:, 3:], ref_continuous_signs(ref))


def test_local_action_from_deltas_is_the_per_row_product():
    rng = np.random.default_rng(17)
    pose = np.r_[0.5, 0.0, 0.2, spatial.quat_normalize(rng.normal(size=4))]
    deltas = np.concatenate([rng.normal(size=(16, 3)) * 1e-3, rng.normal(size=(16, 4))], axis=1)
    act = policies.LocalAction.from_deltas(1.0, pose, 1.0 + 0.02 * np.arange(1, 17), deltas,
                                            np.array([1.0, 0, 0, 0]), np.zeros(6), np.zeros(6))
    ref = np.array([spatial.quat_multiply(pose[3:], d) for d in deltas[:, 3:]])
    assert _same(act.motion.poses[:, 3:], ref)


# -- the command path -----------------------------------------------------------------------------
def test_vec_fast_path_is_the_numpy_conversion():
    rng = np.random.default_rng(3)
    big = rng.normal(size=(6, 2))
    values = [rng.normal(size=6), list(rng.normal(size=6)), big[:, 0], np.arange(6),
              np.arange(6, dtype=np.float32) / 3, rng.normal(size=6).astype(">f8"),
              np.full(6, 1e308), [np.nan, 0, 0, 0, 0, 0], np.array([0, 0, np.inf, 0, 0, 0]),
              np.zeros(5), np.zeros((2, 3)), "abcdef", [1, 2, "x", 4, 5, 6]]
    for v in values:
        try:
            ref = ref_vec("w", v, 6)
        except CommandRejected as exc:
            with pytest.raises(CommandRejected) as got:
                _vec("w", v, 6)
            assert str(got.value) == str(exc)
            continue
        out = _vec("w", v, 6)
        assert _same(out, ref) and not out.flags.writeable
        if isinstance(v, np.ndarray):
            assert not np.shares_memory(out, v)


@pytest.fixture(scope="module")
def model():
    be = make_backend("pybullet")
    m = RobotModel(be.urdf, *be.tool.tcp_in_flange())
    be.close()
    return m


def _stream(rng, n: int):
    """Commands the way the scheduler streams them: force settings that change every few ticks
    (raw wrench, frame and axes), a new pose target and feed-forward at every tick."""
    settings = None
    for k in range(n):
        if k % 7 == 0:
            axes = tuple(bool(b) for b in rng.random(6) < 0.4) if k % 14 else (False,) * 6
            frame = rng.normal(size=4)
            settings = dict(wrench=rng.uniform(-20, 20, 6) * np.array(axes, float),
                            force_frame=frame / np.linalg.norm(frame) * (1 + 1e-9 * k),
                            force_axes=axes, stiffness=np.array([4000.0] * 3 + [250.0] * 3),
                            max_contact_wrench=np.array([50.0] * 3 + [30.0] * 3),
                            max_force_axis_speed=(0.05, 0.5))
        q = rng.normal(size=4)
        pose = np.r_[rng.uniform([0.3, -0.2, 0.1], [0.6, 0.2, 0.4]), q / np.linalg.norm(q)]
        yield k % 7 == 0, settings, pose, rng.normal(size=6) * 0.05, rng.normal(size=6)


def test_streamed_commands_install_bitwise_like_full_ones(model):
    """``with_motion`` + the controller's shared-settings install == a full construction and
    install at every tick: the same command fields and the same packed command and force-loop
    state (filter, reference, integral and contact flags carried over)."""
    rng = np.random.default_rng(29)
    fast, full = (HybridForcePositionController(model) for _ in range(2))
    z0 = rng.normal(size=fast._Z.shape)
    z0[18:24] = rng.random(6) < 0.5
    fast._Z[:], full._Z[:] = z0, z0
    base = None
    shared = 0
    for new_settings, kw, pose, twist, accel in _stream(rng, 300):
        ref = MotionForceCommand(pose=pose, twist=twist, accel=accel, **kw)
        if new_settings:
            base = cmd = MotionForceCommand(pose=pose, twist=twist, accel=accel, **kw)
        else:
            cmd = base.with_motion(pose, twist, accel)
        for name in ref.__dataclass_fields__:
            assert _same(getattr(cmd, name), getattr(ref, name)), name
        shared += fast._shares_settings(cmd)
        assert not full._shares_settings(ref)
        fast.set_command(cmd)
        full.set_command(ref)
        assert _same(fast._P, full._P) and _same(fast._Z, full._Z)
        fast.advance_target(1e-3)  # the packed target may be moved in place between commands
        full.advance_target(1e-3)
    assert shared > 200  # the stream really took the shared path


def test_streamed_commands_are_checked_like_full_ones(model):
    ctl = HybridForcePositionController(model)
    q = spatial.quat_normalize(np.array([0.0, 1.0, 0.0, 0.0]))
    base = MotionForceCommand(pose=np.r_[0.5, 0.0, 0.3, q])
    ctl.set_command(base)
    for pose, twist, match in ((np.r_[0.5, 0.0, 1.5, q], np.zeros(6), "outside the workspace"),
                               (np.r_[0.5, 0.0, 0.3, q], np.r_[2.0, 0, 0, 0, 0, 0], "above the")):
        for cmd in (base.with_motion(pose, twist, np.zeros(6)),
                    MotionForceCommand(pose=pose, twist=twist)):
            with pytest.raises(CommandRejected, match=match):
                ctl.set_command(cmd)
    with pytest.raises(CommandRejected, match="pose: non-finite"):
        base.with_motion(np.r_[0.5, np.nan, 0.3, q], np.zeros(6), np.zeros(6))
    bad = base.with_motion(np.r_[0.5, 0.0, 0.3, q], np.zeros(6), np.zeros(6))
    bad.twist.setflags(write=True)  # changed after validation: the full checks apply
    bad.twist[0] = np.nan
    with pytest.raises(CommandRejected, match="twist: non-finite"):
        ctl.set_command(bad)
    shared = base.with_motion(np.r_[0.5, 0.0, 0.3, q], np.zeros(6), np.zeros(6))
    shared.stiffness.setflags(write=True)  # a settings array made writeable: no shortcut
    assert not ctl._shares_settings(shared)
    shared.stiffness.setflags(write=False)
    assert ctl.cmd is base and ctl.rejected == 5


# -- sensor noise and the local policy ------------------------------------------------------------
def test_ft_noise_is_bitwise_the_array_version():
    a, b = make_backend("pybullet", ft_noise=(0.05, 0.002), seed=4), make_backend(
        "pybullet", ft_noise=(0.05, 0.002), seed=4)
    try:
        rng = np.random.default_rng(0)
        for _ in range(200):
            w = rng.normal(size=6) * 30
            assert _same(a._noisy(w), ref_noisy(b, w))
    finally:
        a.close()
        b.close()


def test_local_policy_phi_terms_give_the_same_outputs():
    from fp_adapter.learning.local_inference import fold_batchnorm
    from fp_adapter.learning.local_network import LocalPolicyConfig, LocalPolicyNet

    torch.manual_seed(0)
    cfg = LocalPolicyConfig(image_size=32, history=8, horizon=4)
    net = LocalPolicyNet(cfg).eval()
    with torch.no_grad():  # non-trivial FiLM and statistics
        for p in net.parameters():
            p.add_(0.05 * torch.randn_like(p))
        net.phi_mean.normal_()
        net.proprio_mean.normal_()
    vision = fold_batchnorm(net.vision)
    with torch.inference_mode():
        for _ in range(3):
            phi = torch.randn(1, cfg.phi_dim)
            img = torch.randint(0, 255, (1, 3, 32, 32), dtype=torch.uint8)
            pro = torch.randn(1, cfg.history, cfg.proprio_dim)
            cond = net.condition(phi)
            z = vision(net.image_input(img), net.norm_input("phi", phi))
            assert torch.equal(z, vision(net.image_input(img), cond.phi_n,
                                         vision.film_terms(cond.phi_n)))
            ref, out = net.predict_from(z, pro, phi), net.predict_from(z, pro, phi, cond)
            assert all(torch.equal(ref[k], out[k]) for k in ref)


# -- end to end -----------------------------------------------------------------------------------
def _readable(monkeypatch) -> None:
    """Swap this round's fast paths for the readable versions in every loaded module."""
    from fp_adapter.runtime.scheduler import Scheduler
    from fp_adapter_sims.base import Backend

    refs = {
        "row_dots": lambda a, b: np.array([a[i] @ b[i] for i in range(a.shape[0])]).reshape(-1),
        "continuous_signs": ref_continuous_signs,
        "unit_quats": lambda q: np.array([spatial.quat_normalize(r) for r in q]).reshape(-1, 4),
        "quat_to_matrix_rows": lambda q: np.array([spatial.quat_to_matrix(r) for r in q]),
        "matrix_to_quat_rows": lambda R: np.array([spatial.matrix_to_quat(r) for r in R]),
        "quat_multiply_rows": lambda a, q: np.array([spatial.quat_multiply(a, r) for r in q]),
        "_exp_and_right_jacobian": lambda r: (spatial.rotvec_to_matrix(r),
                                              planning.right_jacobian(r)),
    }
    shipped = {name: getattr(spatial, name, None) or getattr(planning, name) for name in refs}
    for modname, mod in list(sys.modules.items()):
        if mod is None or not modname.startswith((
                "fp_adapter", "fp_adapter_sims", "fp_adapter_plugins")):
            continue
        for name, fn in shipped.items():
            if getattr(mod, name, None) is fn:
                monkeypatch.setattr(mod, name, refs[name])

    class RefHermite:
        def __init__(self, t, tq):
            self.t, self.tq = t, tq

        def __call__(self, x):
            return ref_hermite(self.t, x, self.tq)

    monkeypatch.setattr(action_chunk, "_Hermite", RefHermite)
    monkeypatch.setattr(Backend, "_noisy", ref_noisy)
    # every command built in full and installed through the checks of a new command
    monkeypatch.setattr(Scheduler, "_cmd_settings", property(lambda self: (None,) * 3,
                                                             lambda self, value: None),
                        raising=False)
    monkeypatch.setattr(HybridForcePositionController, "_shares_settings", lambda self, cmd: False)


@pytest.mark.slow  # ~1-2 min: an evaluation worker, 2 x 5.4 s of the reference trial
def test_seeded_trial_trace_is_bitwise_the_readable_paths_trace(monkeypatch):
    """The issue's reference trial (push-and-flip, vision-global + the shipped local policy,
    seed 20000) run past its first contact (local authority from ~4.8 s), once with the fast
    paths and once with the readable ones."""
    from pathlib import Path

    from fp_adapter.evaluation.eval_runs import EvalSpec, _Worker

    ckpt = Path(__file__).resolve().parents[1] / "plugins" / "checkpoints" / \
        "local_force_push-and-flip"
    spec = EvalSpec(task="push-and-flip", policy="vision-global", method="force-policy",
                    local=str(ckpt), trials=1, seed=20000, latency_s=0.1, local_latency_s=0.005,
                    max_seconds=5.4)
    w = _Worker(spec)
    try:
        fast = w.run(20000)
        with monkeypatch.context() as m:
            _readable(m)
            ref = w.run(20000)
    finally:
        w.close()
    assert fast.sim_s == ref.sim_s == 5.4
    assert fast.scheduler == ref.scheduler and fast.local == ref.local
    assert fast.scheduler["local_applied"] > 5 and fast.scheduler["global_applied"] > 1
    for key in ("t", "wrench", "tcp_pose", "authority"):
        assert _same(fast.trace[key], ref.trace[key]), key
