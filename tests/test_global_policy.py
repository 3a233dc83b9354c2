"""The global-policy interface: adapters for common shapes, output conversion, phi, discovery and
validation (no simulator: observations are built by hand)."""

from __future__ import annotations

import types

import click
import numpy as np
import pytest
import torch

from fp_adapter.plugins.global_policy import (
    DERIVED_PHI_DIM,
    CallableAdapter,
    InferClientAdapter,
    LeRobotAdapter,
    NativeAdapter,
    adapt,
    derive_phi,
    find_candidates,
    lerobot_batch,
    observation_dict,
    policy_shape,
    select_candidate,
    to_action_chunk,
    validate_policy,
)
from fp_adapter.plugins.hookspecs import hookimpl
from fp_adapter.plugins.manager import PluginError
from fp_adapter.runtime.action_chunk import ActionChunk, ChunkError
from fp_adapter.runtime.policies import Observation

POSE = np.array([0.5, 0.0, 0.2, 0.0, 1.0, 0.0, 0.0])  # tool pointing down


def _obs(t: float = 1.0, size: int = 8) -> Observation:
    rgb = np.zeros((size, size, 3), np.uint8)
    rgb[:, : size // 2, 0] = 200
    images = {"global": {"rgb": rgb, "depth": None, "t": t - 0.03, "K": np.eye(3),
                         "pose": np.array([1.0, 0, 0.5, 1, 0, 0, 0])}}
    extra = {"t": t, "tcp_pose": POSE, "images": images, "gripper": 0.0,
             "meta": {"task": "push-and-flip"}}
    return Observation(t, POSE.copy(), np.zeros(6), np.array([1.0, 0, 0, 0, 0, 0]), None, extra)


def _line(n: int = 10, dx: float = 0.01) -> np.ndarray:
    poses = np.repeat(POSE[None], n, axis=0)
    poses[:, 0] += dx * np.arange(n)
    return poses


# -- observation and outputs ------------------------------------------------------------------------
def test_observation_dict_takes_state_from_the_observation_and_sensors_from_extra():
    obs = _obs(2.5)
    d = observation_dict(obs)
    assert d["t"] == 2.5 and np.array_equal(d["tcp_pose"], POSE)
    assert d["wrench"][0] == 1.0 and d["images"]["global"]["rgb"].shape == (8, 8, 3)
    assert observation_dict(Observation(0.0, POSE, np.zeros(6), np.zeros(6)))["images"] == {}


def test_output_forms_convert_to_the_same_chunk():
    t0 = 1.0
    ref = to_action_chunk({"t": t0 + 0.1 * np.arange(10), "poses": _line()}, t0)
    for out in ({"t_rel": 0.1 * np.arange(10), "poses": _line()},
                {"dt": 0.1, "actions": _line()},
                _line(),
                torch.tensor(_line())[None],
                ActionChunk(t=t0 + 0.1 * np.arange(10), poses=_line(), t_obs=t0)):
        ch = to_action_chunk(out, t0)
        assert np.allclose(ch.t, ref.t) and np.allclose(ch.poses, ref.poses) and ch.t_obs == t0
    grip = to_action_chunk(np.hstack([_line(), np.full((10, 1), 0.04)]), t0)
    assert np.allclose(grip.gripper, 0.04) and grip.poses.shape == (10, 7)
    ch = to_action_chunk((_line(), np.arange(5.0)), t0)
    assert np.array_equal(ch.phi, np.arange(5.0))
    ch = to_action_chunk({"poses": _line(), "phi": torch.ones(3)}, t0, action_dt=0.05)
    assert np.allclose(np.diff(ch.t), 0.05) and np.array_equal(ch.phi, np.ones(3))


@pytest.mark.parametrize("out, match", [
    (None, "returned None"),
    ({"pose": _line()}, "without 'poses' or 'actions'"),
    ({"poses": np.zeros((10, 6))}, r"shape \(10, 6\): expected \(N, 7\)"),
    ({"poses": _line(), "t": np.arange(3.0)}, "3 times for 10 poses"),
    ({"poses": _line(), "dt": -0.1}, "dt = -0.1 s must be finite and > 0"),
    ("not numbers", "output is not numeric"),
])
def test_malformed_outputs_name_the_problem(out, match):
    with pytest.raises(ChunkError, match=match):
        to_action_chunk(out, 0.0)


def test_derived_phi_encodes_the_chunk_motion_and_the_image():
    obs = observation_dict(_obs())
    ch = to_action_chunk(_line(10, 0.01), 1.0)
    phi = derive_phi(obs, ch)
    assert phi.shape == (DERIVED_PHI_DIM,) and np.all(np.isfinite(phi))
    pos = phi[:24].reshape(8, 3)
    assert pos[0, 0] == pytest.approx(0.0) and pos[-1, 0] == pytest.approx(0.09)
    assert np.allclose(phi[24:48], 0.0, atol=1e-9), "no rotation in the chunk"
    img = phi[48:].reshape(4, 4, 3)
    assert img[:, :2, 0] == pytest.approx(200 / 255) and np.allclose(img[:, 2:, 0], 0.0)
    no_img = derive_phi({**obs, "images": {}}, ch)
    assert np.allclose(no_img[48:], 0.0)


# -- adapters ------------------------------------------------------------------------------------
class FakeLeRobot(torch.nn.Module):
    """LeRobot's shape: reset / select_action / predict_action_chunk on a batch of tensors."""

    def __init__(self, with_chunk: bool = True, steps: int = 4) -> None:
        super().__init__()
        self.lin = torch.nn.Linear(1, 1)
        self.config = types.SimpleNamespace(n_action_steps=steps)
        self.queue: list = []
        self.batches: list = []
        self.resets = 0
        if not with_chunk:
            self.predict_action_chunk = None

    def reset(self) -> None:
        self.resets += 1
        self.queue = []

    def _chunk(self, batch):
        self.batches.append(batch)
        state = batch["observation.state"][0]
        a = state.repeat(6, 1).clone()
        a[:, 0] += 0.01 * torch.arange(6)
        return a[None]

    def predict_action_chunk(self, batch):  # noqa: F811 - replaced by None in one variant
        return self._chunk(batch)

    def select_action(self, batch):
        if not self.queue:
            self.queue = list(self._chunk(batch)[0])
        return self.queue.pop(0)[None]


def test_lerobot_adapter_uses_predict_action_chunk_and_the_batch_layout():
    pol = FakeLeRobot()
    ad = adapt(pol)
    assert isinstance(ad, LeRobotAdapter) and ad.call_name == "predict_action_chunk"
    ad.reset()
    ch = ad(_obs())
    assert pol.resets == 1 and ch.poses.shape == (6, 7) and np.allclose(ch.gripper, 0.0)
    assert np.allclose(np.diff(ch.t), 0.1) and ch.t[0] == 1.0 and ch.phi is not None
    b = pol.batches[0]
    assert tuple(b["observation.state"].shape) == (1, 8)
    assert tuple(b["observation.images.global"].shape) == (1, 3, 8, 8)
    assert float(b["observation.images.global"].max()) == pytest.approx(200 / 255)
    assert b["task"] == ["push-and-flip"]


def test_lerobot_adapter_drains_select_action_when_there_is_no_chunk_method():
    pol = FakeLeRobot(with_chunk=False, steps=4)
    ad = adapt(pol)
    assert ad.call_name == "select_action" and ad.steps == 4
    ch = ad(_obs())
    assert ch.poses.shape == (4, 7) and np.allclose(np.diff(ch.poses[:, 0]), 0.01)


def test_infer_client_adapter_and_its_reply_checks():
    class Client:
        def __init__(self) -> None:
            self.seen = []

        def infer(self, obs):
            self.seen.append(obs)
            return {"actions": _line(5), "dt": 0.2, "phi": np.ones(4)}

    c = Client()
    ad = adapt(c)
    assert isinstance(ad, InferClientAdapter)
    ch = ad(_obs(3.0))
    assert np.allclose(ch.t, 3.0 + 0.2 * np.arange(5)) and np.array_equal(ch.phi, np.ones(4))
    assert set(c.seen[0]) >= {"t", "tcp_pose", "tcp_twist", "wrench", "images"}
    assert not ad.phi_derived

    class Bad:
        def infer(self, obs):
            return [1, 2, 3]

    with pytest.raises(ChunkError, match="infer\\(\\) returned list"):
        adapt(Bad())(_obs())


def test_native_and_callable_adapters():
    class Native:
        action_dt = 0.05
        image_size = 32
        cameras = ("global",)

        def reset(self):
            self.n = 0

        def __call__(self, obs):
            self.n += 1
            return _line(4)

    n = Native()
    ad = adapt(n)
    assert isinstance(ad, NativeAdapter) and ad.image_size == 32 and ad.cameras == ("global",)
    ad.reset()
    assert np.allclose(np.diff(ad(_obs()).t), 0.05) and n.n == 1 and ad.phi_derived

    def policy(obs):
        return {"poses": _line(3), "dt": 0.1}

    ad = adapt(policy)
    assert isinstance(ad, CallableAdapter)
    ad.reset()  # a function has no reset: nothing happens
    assert ad(_obs()).poses.shape == (3, 7)


def test_shapes_are_told_from_helpers_classes_and_decorators():
    def policy(obs):
        return _line()

    def helper(x, y):
        return x

    def uses_observation(observation, scale=1.0):
        return _line()

    class Cls:
        def reset(self):
            pass

        def __call__(self, obs):
            return _line()

    assert policy_shape(policy) == "callable"
    assert policy_shape(uses_observation) == "callable"
    assert policy_shape(helper) is None
    assert policy_shape(Cls) is None and policy_shape(Cls()) == "native"
    assert policy_shape(hookimpl) is None, "the pluggy marker is not a policy"
    assert policy_shape(click.Command("x")) is None
    assert policy_shape(np) is None and policy_shape(3) is None
    with pytest.raises(ValueError, match="not a supported policy shape"):
        adapt(helper)


# -- discovery and validation ---------------------------------------------------------------------
def test_discovery_in_a_module_and_selection():
    mod = types.ModuleType("user_mod")
    exec("import numpy as np\n"
         "from fp_adapter.plugins.hookspecs import hookimpl\n"
         "def helper(a, b):\n    return a\n"
         "def _private(obs):\n    return None\n"
         "def policy(obs):\n    '''Hold still.'''\n"
         "    return {'poses': [obs['tcp_pose']], 'dt': 0.1}\n",
         mod.__dict__)
    cands = find_candidates(mod)
    assert [c.name for c in cands] == ["policy"] and cands[0].description == "Hold still."
    assert select_candidate(cands, None, "user_mod.py").name == "policy"
    with pytest.raises(PluginError, match="no policy named 'other' \\(found: policy"):
        select_candidate(cands, "other", "user_mod.py")
    with pytest.raises(PluginError, match="no global policy found"):
        select_candidate([], None, "user_mod.py")


def test_validate_policy_accepts_a_good_policy_and_reports_its_chunk(monkeypatch):
    import fp_adapter.plugins.global_policy as gp

    clock = types.SimpleNamespace(now=100.0)  # a fake perf_counter the policy advances
    monkeypatch.setattr(gp, "time", types.SimpleNamespace(perf_counter=lambda: clock.now))

    def policy(obs, took=0.25):
        clock.now += took
        return {"poses": _line(10, 0.002), "dt": 0.1, "phi": np.zeros(16)}

    rep = validate_policy(CallableAdapter(policy, "object 'policy'"), _obs(), "x.py",
                          deadline_s=1.0)
    assert rep == {"waypoints": 10, "horizon_s": 0.9, "inference_s": 0.25,
                   "phi_dim": 16, "phi_derived": False}
    slow = CallableAdapter(lambda obs: policy(obs, took=1.5), "object 'policy'")
    with pytest.raises(PluginError, match="first inference took 1.50 s, more than the "
                                          "validation deadline of 1.00 s"):
        validate_policy(slow, _obs(), "x.py", deadline_s=1.0)


def test_validate_policy_rejects_a_chunk_from_the_future_and_a_2d_phi():
    def future(obs):
        return ActionChunk(t=obs["t"] + 1 + 0.1 * np.arange(3), poses=_line(3), t_obs=obs["t"] + 1)

    with pytest.raises(PluginError, match="t_obs 2.0000 s is later than the observation"):
        validate_policy(CallableAdapter(future, "f"), _obs(1.0), "x.py")
    with pytest.raises(PluginError, match=r"phi has shape \(2, 2\)"):
        validate_policy(CallableAdapter(lambda obs: ActionChunk(
            t=obs["t"] + np.arange(2.0), poses=_line(2), t_obs=obs["t"], phi=np.zeros((2, 2))),
            "f"), _obs(), "x.py")


def test_lerobot_batch_without_images():
    b = lerobot_batch({"tcp_pose": POSE, "wrench": np.zeros(6)})
    assert set(b) == {"observation.state", "observation.wrench", "task"}
