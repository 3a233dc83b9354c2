"""Checkpoints of the local force policy: a directory that loads without unpickling anything.

Layout (every file written atomically: a hidden temp file in the same directory, fsync,
``os.replace``, directory fsync; the weights are written before the config that describes them)::

    CKPT_DIR/
        config.json          format, version, fp_adapter_version, ``model`` (the
                             :class:`~fp_adapter.learning.local_network.LocalPolicyConfig`: fully
                             describes the network), ``features`` (proprioception layout, dt, camera,
                             label method, action_targets: "commanded" | "measured" |
                             "hybrid"; absent in checkpoints from before the command
                             stream), ``phi`` (where phi comes from, its size), ``training``
                             (the run's settings and provenance), ``weights_sha256`` (of the
                             weights file) and ``checkpoint_sha256`` (:func:`checkpoint_digest`:
                             the canonical JSON of everything else in config.json together with
                             the weights, so an edited ``model.history`` does not load silently)
        model.safetensors    the state dict (float32 weights, BatchNorm buffers, normalisation
                             statistics ``<name>_mean`` / ``<name>_std``)
        train_state.*        optional, for ``--resume`` (:mod:`fp_adapter.learning.training`)

:func:`load_checkpoint` validates everything before it allocates a network and raises
:class:`CheckpointError` (a ``ValueError``) naming the file and the field or tensor: an unknown
format or version, a config that does not build a network or exceeds a size limit
(:data:`MODEL_LIMITS`, :data:`MAX_PARAMETERS`), a weights file that is too large, is not
safetensors or does not match its hash, a config that does not match ``checkpoint_sha256`` (or has
none: checkpoints written before configs were hashed fail closed; :func:`rehash_checkpoint` adds
the hash once the config has been checked), a missing / unexpected / wrongly shaped tensor (the
shapes are read from the safetensors header and compared with a network built on torch's ``meta``
device, which allocates nothing) and a non-finite one.
"""

from __future__ import annotations

import hashlib
import json
import os
from pathlib import Path
from typing import Any

import torch

from fp_adapter import __version__
from fp_adapter.atomic_io import atomic_write
from fp_adapter.learning.local_dataset import DT, PROPRIO_FEATURES
from fp_adapter.learning.local_network import STAT_NAMES, LocalPolicyConfig, LocalPolicyNet

__all__ = [
    "CHECKPOINT_FORMAT",
    "CHECKPOINT_VERSION",
    "CONFIG_FILE",
    "WEIGHTS_FILE",
    "HASH_FIELD",
    "MODEL_LIMITS",
    "MAX_PARAMETERS",
    "CheckpointError",
    "canonical_json",
    "checkpoint_digest",
    "config_bytes",
    "check_checkpoint_hash",
    "check_layout",
    "check_model_limits",
    "check_parameter_count",
    "read_weights",
    "rehash_checkpoint",
    "safetensors_layout",
    "save_checkpoint",
    "load_checkpoint",
    "read_config",
    "tensors_to_bytes",
    "bytes_to_tensors",
]

CHECKPOINT_FORMAT = "fp_adapter.local_policy"
CHECKPOINT_VERSION = 1
CONFIG_FILE = "config.json"
WEIGHTS_FILE = "model.safetensors"
HASH_FIELD = "checkpoint_sha256"

# Upper limits of the size fields of LocalPolicyConfig (the config enforces the lower ones). Far
# above anything trained here (the shipped policy: widths (16, 32, 64, 128), history 32, horizon
# 16, mip_hidden 256, 1.39 M parameters) and far below sizes that exhaust memory
# (mip_hidden = 100000 alone asks for ~40 GB).
MODEL_LIMITS: dict[str, int] = {
    "image_size": 512, "widths": 1024, "blocks_per_stage": 8, "embed_dim": 2048,
    "phi_dim": 4096, "proprio_dim": 256, "history": 1000, "horizon": 500, "gru_hidden": 2048,
    "head_hidden": 2048, "mip_hidden": 4096,
}
# Parameters + buffers of a network a checkpoint may describe (float32: 400 MB).
MAX_PARAMETERS = 100_000_000
_HEADER_MAX_BYTES = 100_000_000  # safetensors' own limit on its JSON header

# safetensors dtype names -> torch dtypes (the ones a state dict of ours can hold).
_ST_DTYPES = {"F64": torch.float64, "F32": torch.float32, "F16": torch.float16,
              "BF16": torch.bfloat16, "I64": torch.int64, "I32": torch.int32,
              "I16": torch.int16, "I8": torch.int8, "U8": torch.uint8, "BOOL": torch.bool}


class CheckpointError(ValueError):
    """A checkpoint that cannot be used: ``path`` (file), ``field`` (key or tensor), ``reason``."""

    def __init__(self, path: str | os.PathLike, field: str, reason: str) -> None:
        super().__init__(f"{path}: {field}: {reason}")
        self.path = str(path)
        self.field = field
        self.reason = reason

    def __reduce__(self):  # picklable despite the custom signature
        return (type(self), (self.path, self.field, self.reason))


# -- hashing ------------------------------------------------------------------------------------
def canonical_json(obj: Any) -> bytes:
    """The canonical UTF-8 JSON of ``obj``: sorted keys, no whitespace. A config re-read from its
    file gives the same bytes (Python floats round-trip exactly through JSON)."""
    return json.dumps(obj, sort_keys=True, separators=(",", ":"), ensure_ascii=False).encode()


def config_bytes(conf: dict[str, Any]) -> bytes:
    """How a checkpoint's ``config.json`` is written (indented, sorted keys, final newline)."""
    return (json.dumps(conf, indent=2, sort_keys=True) + "\n").encode()


def checkpoint_digest(conf: dict[str, Any], weights: bytes) -> str:
    """SHA-256 (hex) of ``canonical_json(conf without HASH_FIELD)``, a NUL byte, then the weights
    file's bytes: one hash over the config and the weights together."""
    body = {k: v for k, v in conf.items() if k != HASH_FIELD}
    h = hashlib.sha256(canonical_json(json.loads(json.dumps(body))))
    h.update(b"\0")
    h.update(weights)
    return h.hexdigest()


def _rehash_hint(directory: Path) -> str:
    return (f"after checking that {CONFIG_FILE} describes the weights beside it, add the hash "
            f"with: python -c \"from fp_adapter.learning.local_checkpoint import rehash_checkpoint; "
            f"rehash_checkpoint('{directory}')\"")


def check_checkpoint_hash(config_path: Path, conf: dict[str, Any], weights: bytes) -> None:
    """:class:`CheckpointError` unless ``conf[HASH_FIELD]`` is :func:`checkpoint_digest` of
    ``conf`` and ``weights`` (checkpoints without the field fail closed)."""
    want = conf.get(HASH_FIELD)
    if want is None:
        raise CheckpointError(config_path, HASH_FIELD, "missing: the checkpoint predates hashed "
                              "configs and is not loaded; " + _rehash_hint(config_path.parent))
    if not isinstance(want, str):
        raise CheckpointError(config_path, HASH_FIELD, f"expected a hex string, got {want!r}")
    if checkpoint_digest(conf, weights) != want:
        raise CheckpointError(config_path, HASH_FIELD, "does not match the SHA-256 of this "
                              "config and its weights: the config was edited after it was "
                              "written (or the files are mixed); retrain, or restore the "
                              "original config.json")


def _read_json_object(path: Path) -> dict[str, Any]:
    """The JSON object in ``path``, or :class:`CheckpointError` naming the file."""
    try:
        obj = json.loads(path.read_text())
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise CheckpointError(path, "file", f"not JSON ({exc})") from None
    if not isinstance(obj, dict):
        raise CheckpointError(path, "file", "not a JSON object")
    return obj


def rehash_checkpoint(directory: str | os.PathLike) -> Path:
    """Write ``HASH_FIELD`` into ``directory/config.json`` (atomically) for the weights beside it
    (``config["weights"]``, default ``model.safetensors``), e.g. for a checkpoint written before
    configs were hashed. It vouches for whatever the config now says, so check it first. The
    weights must still match the config's ``weights_sha256``. Returns the config's path."""
    d = Path(directory)
    cpath = d / CONFIG_FILE
    conf = _read_json_object(cpath)
    wpath = d / _weights_name(cpath, conf.get("weights", WEIGHTS_FILE))
    data = wpath.read_bytes()
    if hashlib.sha256(data).hexdigest() != conf.get("weights_sha256"):
        raise CheckpointError(wpath, "file", f"SHA-256 differs from {CONFIG_FILE}'s "
                                             f"weights_sha256: not re-hashing mismatched files")
    conf[HASH_FIELD] = checkpoint_digest(conf, data)
    atomic_write(cpath, config_bytes(conf))
    return cpath


def _weights_name(config_path: Path, name: Any) -> str:
    """The weights file named by a config: a plain file name beside it, nothing else."""
    if not isinstance(name, str) or not name or Path(name).name != name or name in (".", ".."):
        raise CheckpointError(config_path, "weights", f"expected a file name beside "
                                                      f"{CONFIG_FILE}, got {name!r}")
    return name


def read_weights(path: Path, max_bytes: int | None = None) -> bytes:
    """The bytes of the weights file ``path``, refusing (before reading) one larger than
    ``max_bytes`` (default: what :data:`MAX_PARAMETERS` float64 values and a header fill)."""
    if not path.is_file():
        raise CheckpointError(path, "file", "missing")
    limit = 8 * MAX_PARAMETERS + _HEADER_MAX_BYTES if max_bytes is None else max_bytes
    size = path.stat().st_size
    if size > limit:
        raise CheckpointError(path, "file", f"{size} bytes, over the limit of {limit} bytes")
    return path.read_bytes()


# -- tensors ------------------------------------------------------------------------------------
def tensors_to_bytes(tensors: dict[str, torch.Tensor], metadata: dict[str, str] | None = None) -> bytes:
    """safetensors bytes of CPU-contiguous copies of ``tensors``."""
    from safetensors.torch import save

    return save({k: v.detach().to("cpu").contiguous().clone() for k, v in tensors.items()},
                metadata=metadata)


def bytes_to_tensors(data: bytes, path: str | os.PathLike) -> dict[str, torch.Tensor]:
    """Parse safetensors bytes; :class:`CheckpointError` naming ``path`` when they are not."""
    from safetensors.torch import load

    try:
        return load(data)
    except Exception as exc:  # safetensors raises its own error types (and a few builtins)
        raise CheckpointError(path, "file", f"not a readable safetensors file "
                                            f"({type(exc).__name__}: {exc})") from None


def safetensors_layout(data: bytes, path: str | os.PathLike
                       ) -> dict[str, tuple[tuple[int, ...], torch.dtype]]:
    """``{tensor name: (shape, dtype)}`` from the header of safetensors bytes, without
    materialising any tensor (format: an 8-byte little-endian header length, then a JSON
    header)."""
    def bad(reason: str) -> CheckpointError:
        return CheckpointError(path, "file", f"not a readable safetensors file ({reason})")

    if len(data) < 8:
        raise bad("shorter than its 8-byte header length")
    n = int.from_bytes(data[:8], "little")
    if n > min(len(data) - 8, _HEADER_MAX_BYTES):
        raise bad(f"header length {n} exceeds the file")
    try:
        header = json.loads(data[8:8 + n])
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise bad(f"header is not JSON: {exc}") from None
    if not isinstance(header, dict):
        raise bad("header is not a JSON object")
    out: dict[str, tuple[tuple[int, ...], torch.dtype]] = {}
    for name, entry in header.items():
        if name == "__metadata__":
            continue
        shape = entry.get("shape") if isinstance(entry, dict) else None
        dtype = _ST_DTYPES.get(entry.get("dtype")) if isinstance(entry, dict) else None
        if (dtype is None or not isinstance(shape, list) or not all(
                isinstance(x, int) and not isinstance(x, bool) and x >= 0 for x in shape)):
            raise CheckpointError(path, name, f"malformed safetensors header entry {entry!r}")
        out[name] = (tuple(shape), dtype)
    return out


def check_parameter_count(path: str | os.PathLike, field: str, n: int,
                          limit: int = MAX_PARAMETERS) -> None:
    """:class:`CheckpointError` when a config describes more than ``limit`` values."""
    if n > limit:
        raise CheckpointError(path, field, f"describes a network of {n} parameters, over the "
                                           f"limit of {limit}")


def check_layout(path: str | os.PathLike, layout: dict[str, tuple[tuple[int, ...], Any]],
                 expected: dict[str, torch.Tensor]) -> None:
    """Names, shapes and dtypes of a weights file (``layout``: name -> (shape, dtype)) against a
    state dict (``expected``, e.g. of a ``meta``-device network): :class:`CheckpointError`
    naming the first missing, unexpected or wrongly shaped / typed tensor."""
    missing = sorted(set(expected) - set(layout))
    unexpected = sorted(set(layout) - set(expected))
    if missing:
        raise CheckpointError(path, missing[0], f"missing tensor ({len(missing)} missing)")
    if unexpected:
        raise CheckpointError(path, unexpected[0], f"unexpected tensor ({len(unexpected)} "
                                                   f"unexpected): the config does not describe it")
    for k, ref in expected.items():
        shape, dtype = layout[k]
        if tuple(shape) != tuple(ref.shape):
            raise CheckpointError(path, k, f"shape {tuple(shape)}, the config's model needs "
                                           f"{tuple(ref.shape)}")
        if dtype != ref.dtype:
            raise CheckpointError(path, k, f"dtype {dtype}, expected {ref.dtype}")


def _features(camera: str, label_method: str, action_targets: str) -> dict[str, Any]:
    return {"proprio": list(PROPRIO_FEATURES), "dt": DT, "camera": camera,
            "label_method": label_method, "action_targets": action_targets,
            "frames": "proprio, actions and the frame relative to the TCP at the observation; "
                      "wrench and mask in interaction-frame axes"}


def save_checkpoint(directory: str | os.PathLike, net: LocalPolicyNet, phi: dict[str, Any],
                    training: dict[str, Any], camera: str = "wrist",
                    label_method: str = "adaptive", action_targets: str = "commanded") -> Path:
    """Write ``model.safetensors`` then ``config.json`` (with ``weights_sha256`` and
    ``checkpoint_sha256``) into ``directory`` (created); ``action_targets``: whether the action
    chunks were learned from the demonstrations' ``"commanded"``, ``"measured"`` or ``"hybrid"`` poses
    (``features.action_targets``)."""
    d = Path(directory)
    d.mkdir(parents=True, exist_ok=True)
    data = tensors_to_bytes(net.state_dict(), {"format": CHECKPOINT_FORMAT})
    atomic_write(d / WEIGHTS_FILE, data)
    cfg = {"format": CHECKPOINT_FORMAT, "version": CHECKPOINT_VERSION,
           "fp_adapter_version": __version__, "model": net.cfg.to_dict(),
           "features": _features(camera, label_method, action_targets), "phi": dict(phi),
           "training": training,
           "weights_sha256": hashlib.sha256(data).hexdigest()}
    cfg = json.loads(json.dumps(cfg))  # exactly what a reader will see (tuples become lists)
    cfg[HASH_FIELD] = checkpoint_digest(cfg, data)
    atomic_write(d / CONFIG_FILE, config_bytes(cfg))
    return d


def check_model_limits(path: str | os.PathLike, model_cfg: LocalPolicyConfig) -> None:
    """:class:`CheckpointError` naming the first size field of ``model_cfg`` over its
    :data:`MODEL_LIMITS` entry."""
    for name, limit in MODEL_LIMITS.items():
        v = getattr(model_cfg, name)
        values = v if isinstance(v, tuple) else (v,)
        if max(values) > limit:
            shown = list(v) if isinstance(v, tuple) else v
            raise CheckpointError(path, f"model.{name}", f"{shown} exceeds the limit of {limit}")


def _expected_state(path: Path, model_cfg: LocalPolicyConfig) -> dict[str, torch.Tensor]:
    """The state dict the config implies, from a network on the ``meta`` device (no memory)."""
    with torch.device("meta"):
        state = LocalPolicyNet(model_cfg).state_dict()
    check_parameter_count(path, "model", sum(v.numel() for v in state.values()))
    return state


def _read(directory: str | os.PathLike) -> tuple[dict[str, Any], bytes]:
    """Config (checked, bounded, hash-verified; ``"model"`` a :class:`LocalPolicyConfig`) and
    the weights' bytes (matching ``weights_sha256``)."""
    path = Path(directory) / CONFIG_FILE
    if not Path(directory).is_dir():
        raise FileNotFoundError(f"{directory}: no such checkpoint directory")
    if not path.is_file():
        raise CheckpointError(path, "file", "missing")
    cfg = _read_json_object(path)
    if cfg.get("format") != CHECKPOINT_FORMAT:
        raise CheckpointError(path, "format", f"is {cfg.get('format')!r}, expected "
                                              f"{CHECKPOINT_FORMAT!r}")
    if cfg.get("version") != CHECKPOINT_VERSION:
        raise CheckpointError(path, "version", f"is {cfg.get('version')!r}; this fp_adapter "
                                               f"reads version {CHECKPOINT_VERSION}")
    try:
        model_cfg = LocalPolicyConfig.from_dict(cfg.get("model"))
    except (TypeError, ValueError) as exc:
        raise CheckpointError(path, "model", str(exc)) from None
    check_model_limits(path, model_cfg)
    feats = cfg.get("features")
    if not isinstance(feats, dict) or feats.get("proprio") != list(PROPRIO_FEATURES):
        raise CheckpointError(path, "features.proprio", "differs from this fp_adapter's layout "
                                                        f"{list(PROPRIO_FEATURES)}")
    if feats.get("dt") != DT or len(PROPRIO_FEATURES) != model_cfg.proprio_dim:
        raise CheckpointError(path, "features.dt", f"is {feats.get('dt')!r}, expected {DT}")
    phi = cfg.get("phi")
    dim = phi.get("dim") if isinstance(phi, dict) else None
    if dim != model_cfg.phi_dim:
        raise CheckpointError(path, "phi.dim", f"is {dim!r}, the model takes {model_cfg.phi_dim}")
    if not isinstance(cfg.get("weights_sha256"), str):
        raise CheckpointError(path, "weights_sha256", "missing")
    wpath = Path(directory) / WEIGHTS_FILE
    data = read_weights(wpath)
    if hashlib.sha256(data).hexdigest() != cfg["weights_sha256"]:
        raise CheckpointError(wpath, "file", f"SHA-256 differs from {CONFIG_FILE}'s "
                                             f"weights_sha256 (truncated, replaced or corrupted)")
    check_checkpoint_hash(path, cfg, data)
    cfg["model"] = model_cfg
    return cfg, data


def read_config(directory: str | os.PathLike) -> dict[str, Any]:
    """Read and check ``config.json`` (format, version, model and its size limits, features,
    phi, and the hash of config and weights together); ``"model"`` is the
    :class:`LocalPolicyConfig`."""
    return _read(directory)[0]


def load_checkpoint(directory: str | os.PathLike,
                    device: str | torch.device = "cpu") -> tuple[LocalPolicyNet, dict[str, Any]]:
    """``(net in eval mode on device, config)``; ``config["model"]`` is the
    :class:`LocalPolicyConfig`. Raises :class:`CheckpointError` (module docstring) or
    ``FileNotFoundError``. Every shape is checked before the network is allocated."""
    cfg, data = _read(directory)
    wpath = Path(directory) / WEIGHTS_FILE
    expected = _expected_state(wpath, cfg["model"])
    check_layout(wpath, safetensors_layout(data, wpath), expected)
    tensors = bytes_to_tensors(data, wpath)
    for k, v in tensors.items():
        if v.is_floating_point() and not bool(torch.isfinite(v).all()):
            raise CheckpointError(wpath, k, "contains NaN or inf")
    for name in STAT_NAMES:
        if not bool((tensors[f"{name}_std"] > 0).all()):
            raise CheckpointError(wpath, f"{name}_std", "normalisation std must be > 0")
    net = LocalPolicyNet(cfg["model"])
    net.load_state_dict(tensors, strict=True)
    return net.to(device).eval(), cfg
