"""openpi's wire protocol both ways: `fp-adapter serve`'s server on loopback, our client
(`--policy ws://HOST:PORT`), the reset extension, errors, and openpi's own client when
`openpi-client` is importable. Needs the extra `fp-adapter[serve]` (skipped otherwise)."""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("msgpack", reason="needs the extra: pip install 'fp-adapter[serve]'")
pytest.importorskip("websockets", reason="needs the extra: pip install 'fp-adapter[serve]'")

from fp_adapter.plugins.global_policy import adapt, to_action_chunk  # noqa: E402
from fp_adapter.serving.openpi_protocol import (  # noqa: E402
    OpenPIClient,
    OpenPIClientAdapter,
    packb,
    round_trip_latency,
    unpackb,
)
from fp_adapter.serving.serve import PolicyServer, sample_observation  # noqa: E402


class Rise:
    """Rises 1 mm per waypoint from the TCP, counts resets, returns a phi and a gripper; raises
    on request."""

    action_dt = 0.1
    image_size = 64
    cameras = ("global",)

    def __init__(self):
        self.resets = 0

    def reset(self):
        self.resets += 1

    def __call__(self, obs):
        if obs["meta"].get("fail"):
            raise RuntimeError("asked to fail")
        assert obs["images"]["global"]["rgb"].flags.writeable  # copies, not message views
        pose = np.asarray(obs["tcp_pose"], float)
        poses = np.repeat(pose[None], 5, axis=0)
        poses[:, 2] += 0.001 * np.arange(1, 6)
        return {"poses": poses, "t_rel": 0.1 * np.arange(1, 6), "gripper": np.full(5, 0.02),
                "phi": np.arange(3.0) + obs["images"]["global"]["rgb"][0, 0, 0]}


@pytest.fixture()
def server():
    policy = Rise()
    srv = PolicyServer(adapt(policy, "rise"), "127.0.0.1", 0)
    srv.start()
    srv.policy = policy
    yield srv
    srv.shutdown()


def test_wire_format_is_openpis():
    a = np.arange(6, dtype=np.float32).reshape(2, 3)
    msg = unpackb(packb({"a": a, "s": np.float32(2.5), "n": None, "nested": {"b": [1, "x"]}}))
    assert msg["a"].dtype == np.float32 and np.array_equal(msg["a"], a)
    assert isinstance(msg["s"], np.float32) and msg["s"] == 2.5 and msg["n"] is None
    assert msg["nested"] == {"b": [1, "x"]}
    import msgpack

    raw = msgpack.unpackb(packb({"a": a}))  # the keys openpi's msgpack_numpy reads
    assert set(raw["a"]) == {b"__ndarray__", b"data", b"dtype", b"shape"}
    assert raw["a"][b"dtype"] == "<f4" and raw["a"][b"shape"] == [2, 3]
    with pytest.raises(ValueError, match="unsupported dtype"):
        packb(np.array([object()]))


def test_served_policy_answers_our_client_with_a_normalised_chunk(server):
    client = OpenPIClient(server.uri)
    assert client.metadata["action_dt"] == 0.1 and client.metadata["cameras"] == ["global"]
    assert client.metadata["fp_adapter"]["reset"] is True
    obs = sample_observation(32)
    reply = client.infer(obs)
    assert reply["actions"].shape == (5, 8) and np.allclose(reply["actions"][:, 7], 0.02)
    assert np.allclose(reply["actions"][:, 2], obs["tcp_pose"][2] + 0.001 * np.arange(1, 6))
    assert np.allclose(reply["t_rel"], 0.1 * np.arange(1, 6))
    assert np.allclose(reply["phi"], np.arange(3.0) + obs["images"]["global"]["rgb"][0, 0, 0])
    assert reply["server_timing"]["infer_ms"] >= 0
    client.reset()
    assert server.policy.resets == 1
    client.close()


def test_ws_adapter_is_a_global_policy_with_the_servers_attributes(server):
    from fp_adapter.runtime.policies import Observation

    ad = OpenPIClientAdapter(server.uri)
    assert ad.cameras == ("global",) and ad.image_size == 64 and ad.action_dt == 0.1
    obs = sample_observation(32)
    ad.reset()
    chunk = ad(Observation(t=obs["t"], tcp_pose=obs["tcp_pose"], tcp_twist=obs["tcp_twist"],
                           wrench=obs["wrench"], extra=obs))
    assert np.allclose(chunk.t, obs["t"] + 0.1 * np.arange(1, 6)) and chunk.phi.shape == (3,)
    assert not ad.phi_derived and server.policy.resets == 1


def test_policy_errors_come_back_as_text_and_the_connection_survives(server):
    client = OpenPIClient(server.uri)
    bad = sample_observation(32)
    bad["meta"]["fail"] = True
    with pytest.raises(RuntimeError, match="asked to fail"):
        client.infer(bad)
    with pytest.raises(RuntimeError, match="expected fp_adapter's observation dict"):
        client.infer({"image": np.zeros(3)})
    assert client.infer(sample_observation(32))["actions"].shape == (5, 8)
    client.close()


def test_reply_without_times_follows_the_exports_timing():
    """An openpi server that answers only {"actions"}: action k is due (k + 1) * action_dt
    after the observation (the policy no longer leads by one step)."""

    class Bare:
        def infer(self, obs):
            return {"actions": np.repeat(np.asarray(obs["tcp_pose"])[None], 4, axis=0)}

    ad = OpenPIClientAdapter.__new__(OpenPIClientAdapter)
    ad.target, ad.action_dt = Bare(), 0.25
    out = ad.infer(sample_observation(16))
    chunk = to_action_chunk(out, 0.5)
    assert np.allclose(chunk.t, 0.5 + 0.25 * np.arange(1, 5))


def test_connection_refused_names_the_uri():
    import socket

    with socket.socket() as s:  # a port nobody listens on
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    with pytest.raises(RuntimeError, match=f"ws://127.0.0.1:{port}: cannot connect"):
        OpenPIClient(f"ws://127.0.0.1:{port}", open_timeout_s=2.0)


def test_malformed_output_of_the_served_policy_is_refused(server):
    server.adapter = adapt(lambda obs: {"poses": np.zeros((3, 6)), "dt": 0.1}, "six")
    client = OpenPIClient(server.uri)
    with pytest.raises(RuntimeError, match="shape"):
        client.infer(sample_observation(16))
    client.close()


def test_round_trip_latency_reports_percentiles(server):
    res = round_trip_latency(server.uri, sample_observation(32), calls=20, warmup=2)
    assert res["calls"] == 20 and 0 < res["p50_ms"] <= res["p95_ms"]
    assert res["message_bytes"] > 2 * 32 * 32 * 3


def test_openpis_own_client_calls_fp_adapter_serve(server):
    wcp = pytest.importorskip("openpi_client.websocket_client_policy",
                              reason="openpi-client is not installed (it pins numpy < 2)")
    client = wcp.WebsocketClientPolicy(host="127.0.0.1", port=server.port)
    assert client.get_server_metadata()["action_dt"] == 0.1
    reply = client.infer(sample_observation(32))
    assert reply["actions"].shape == (5, 8) and np.allclose(reply["t_rel"], 0.1 * np.arange(1, 6))


def test_spawned_server_reports_its_uri_and_a_failed_start_names_the_policy(tmp_path):
    from fp_adapter.serving.serve import bench_serve, spawn_serve

    res = bench_serve(calls=10, image_size=16)  # spawn_serve of a policy holding the pose
    assert res["calls"] == 10 and res["p50_ms"] > 0
    missing = tmp_path / "no_such_policy.py"
    with pytest.raises(RuntimeError, match=r"no_such_policy\.py exited: .*no_such_policy"):
        spawn_serve([str(missing)], timeout_s=60)
