"""Policy specs that need no plug-in file: ``ws://HOST:PORT`` (``wss://`` too), an openpi-style
policy server (:class:`~fp_adapter.serving.openpi_protocol.OpenPIClientAdapter`), and ``lerobot:PATH``,
a LeRobot checkpoint directory (:class:`~fp_adapter.serving.lerobot_policy.LeRobotCheckpointAdapter`).
Accepted wherever a policy is named (``wrap``, ``eval --policy``, ``train --global-policy``,
``serve``). ``--option action_dt=S`` sets a LeRobot checkpoint's action spacing (s),
``--option phi_module=NAME`` the submodule whose input is its φ (``none``: derived φ)."""

from __future__ import annotations

from fp_adapter.plugins.global_policy import Candidate, GlobalPolicyAdapter, PolicyContext

__all__ = ["is_policy_spec", "spec_candidate", "spec_label"]

_WS = ("ws://", "wss://")
_LEROBOT = "lerobot:"


def is_policy_spec(value: str | None) -> bool:
    """Whether ``value`` is a ``ws://`` / ``wss://`` URI or a ``lerobot:PATH`` spec."""
    return isinstance(value, str) and (value.startswith(_WS) or value.startswith(_LEROBOT))


def spec_label(spec: str) -> str:
    """A file-name-safe name for results: ``openpi-HOST-PORT`` or ``lerobot-<dir name>``."""
    if spec.startswith(_LEROBOT):
        from pathlib import Path

        p = Path(spec[len(_LEROBOT):]).expanduser()
        name = p.name
        if p.name == "pretrained_model" and p.parent.parent.name == "checkpoints":
            name = f"{p.parents[2].name}-{p.parent.name}"  # lerobot-train's OUT/checkpoints/STEP
        return f"lerobot-{name or 'checkpoint'}"
    rest = spec.split("://", 1)[1].strip("/")
    return "openpi-" + "".join(c if c.isalnum() or c in "-_." else "-" for c in rest)


def spec_candidate(spec: str) -> Candidate:
    """The candidate of a policy spec; ``ValueError`` for an empty path or host."""
    if spec.startswith(_LEROBOT):
        path = spec[len(_LEROBOT):]
        if not path:
            raise ValueError("--policy lerobot:PATH: give the checkpoint directory")

        def build(ctx: PolicyContext) -> GlobalPolicyAdapter:
            from fp_adapter.serving.lerobot_policy import DEFAULT_ACTION_DT, LeRobotCheckpointAdapter

            try:
                dt = float(ctx.options.get("action_dt", DEFAULT_ACTION_DT))
            except ValueError:
                raise ValueError(f"--option action_dt={ctx.options['action_dt']!r}: expected "
                                 f"seconds") from None
            return LeRobotCheckpointAdapter(path, action_dt=dt,
                                            phi_module=ctx.options.get("phi_module", "default"))

        return Candidate(spec_label(spec), "spec", f"LeRobot checkpoint {path}", spec, False,
                         "a LeRobot checkpoint with its processors", build)
    if not spec.split("://", 1)[1].strip("/"):
        raise ValueError(f"--policy {spec}: give HOST:PORT")

    def build_ws(ctx: PolicyContext) -> GlobalPolicyAdapter:
        from fp_adapter.serving.openpi_protocol import OpenPIClientAdapter

        return OpenPIClientAdapter(spec)

    return Candidate(spec_label(spec), "spec", f"openpi server {spec}", spec, False,
                     "an openpi-style policy server", build_ws)
