"""openpi's own client (``openpi-client``'s ``WebsocketClientPolicy``) calling an ``fp-adapter
serve`` server, from an environment that has only openpi-client (it pins numpy < 2, so it cannot
share fp_adapter's environment). Prints one JSON object: the server's metadata, the reply's keys
and shapes, and the loopback round trip of ``infer`` (ms: p50, p95, max over ``--calls``).

    fp-adapter serve POLICY --port 8000 &                      # fp_adapter's (or LeRobot's) env
    python3 -m venv /tmp/openpi && /tmp/openpi/bin/pip install openpi-client typing_extensions
    /tmp/openpi/bin/python scripts/openpi_client_check.py --port 8000 --calls 200

The observation is fp_adapter's observation dict (two ``--image-size`` px cameras of random pixels,
the tool pointing down), built here with numpy alone.
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np
from openpi_client.websocket_client_policy import WebsocketClientPolicy


def observation(image_size: int, rng: np.random.Generator) -> dict:
    """An observation dict of the tasks' layout (fp_adapter.serving.serve.sample_observation)."""
    K = np.array([[100.0, 0, image_size / 2], [0, 100.0, image_size / 2], [0, 0, 1]])

    def cam() -> dict:
        return {"rgb": rng.integers(0, 256, (image_size, image_size, 3), dtype=np.uint8),
                "t": 0.0, "K": K.copy(), "pose": np.array([0.5, 0.0, 1.0, 0.0, 1.0, 0.0, 0.0])}

    return {"t": 0.5, "tcp_pose": np.array([0.5, 0.0, 0.2, 0.0, 1.0, 0.0, 0.0]),
            "tcp_twist": np.zeros(6), "wrench": np.array([0.0, 0.0, -5.0, 0.0, 0.0, 0.0]),
            "gripper": 0.0, "images": {"global": cam(), "wrist": cam()},
            "meta": {"task": "push-and-flip", "backend": "pybullet"}}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--host", default="127.0.0.1")
    ap.add_argument("--port", type=int, required=True)
    ap.add_argument("--calls", type=int, default=200)
    ap.add_argument("--warmup", type=int, default=5)
    ap.add_argument("--image-size", type=int, default=None,
                    help="camera px [default: the server's image_size, else 128]")
    args = ap.parse_args()

    client = WebsocketClientPolicy(host=args.host, port=args.port)
    meta = client.get_server_metadata()
    size = args.image_size or int(meta.get("image_size", 128))
    rng = np.random.default_rng(0)
    obs = observation(size, rng)
    reply = {}
    for _ in range(args.warmup):
        reply = client.infer(obs)
    ms = []
    for _ in range(args.calls):
        t0 = time.perf_counter()
        reply = client.infer(obs)
        ms.append(1e3 * (time.perf_counter() - t0))
    actions = np.asarray(reply["actions"])
    assert actions.ndim == 2 and actions.shape[1] in (7, 8), actions.shape
    print(json.dumps({
        "server_metadata": meta, "image_size": size, "calls": args.calls,
        "reply": {k: list(np.shape(v)) for k, v in reply.items() if k != "server_timing"},
        "server_infer_ms": reply.get("server_timing", {}).get("infer_ms"),
        "round_trip_ms": {"p50": round(float(np.percentile(ms, 50)), 3),
                          "p95": round(float(np.percentile(ms, 95)), 3),
                          "max": round(float(np.max(ms)), 3)}}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
