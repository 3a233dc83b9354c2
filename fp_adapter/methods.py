"""The names of the project's two kinds of method, defined once (no heavy imports, so the CLI can
build its choices from them at start-up).

* A **run method** says how a trial executes the global policy (``RolloutConfig.method``,
  ``fp-adapter eval/wrap --method``; what each does: ``fp_adapter.evaluation.rollout.METHOD_NOTES``).
* A **frame method** recovers interaction frames from demonstrations (``fp-adapter label
  --method``; the functions: ``fp_adapter.frames.frame_baselines.FRAME_RECOVERY``), the paper's first.
"""

from __future__ import annotations

__all__ = ["RUN_METHODS", "GLOBAL_RUN_METHODS", "FRAME_METHODS"]

#: How a trial runs: the global policy alone with sequential execution, the global policy through
#: the dual-policy scheduler, and Force Policy (+ local force policy, router, hybrid control).
RUN_METHODS: tuple[str, ...] = ("global", "global+scheduler", "force-policy")
#: The run methods without a local policy.
GLOBAL_RUN_METHODS: tuple[str, ...] = ("global", "global+scheduler")
#: Interaction-frame recovery: the paper's adaptive method, then the baselines.
FRAME_METHODS: tuple[str, ...] = ("adaptive", "wrench", "twist", "power", "analytic")
