"""Learned vision-only global policy (the stand-in for RISE-2), for ``fp-adapter wrap``.

The checkpoint's camera images (the global camera; the scrape checkpoints also the wrist camera,
``train-global --camera global+wrist``) + TCP pose -> a 1 s chunk of absolute TCP poses (10
waypoints, 0.1 s apart), position control only; its penultimate feature is phi
(``fp_adapter.learning.vision_policy``). Train it on demonstrations with::

    fp-adapter collect --task push-and-flip --episodes 40 --image-size 64 --out demos/flip64
    fp-adapter train-global demos/flip64 --out checkpoints/vision_flip

and run it with ``fp-adapter wrap plugins/vision_global.py --task flip --option
checkpoint=checkpoints/vision_flip``. Without ``--option checkpoint=...`` it uses
``$FP_ADAPTER_VISION_CHECKPOINT``, else the checkpoint shipped next to this file for the task
(``checkpoints/vision_global_<task>/``). What it achieves is in ``docs/reference-plugins.md``: it
reaches the box and pushes; failing at contact is expected (that is what the paper measures).
"""

from __future__ import annotations

from pathlib import Path

from fp_adapter.plugins.hookspecs import hookimpl

__version__ = "0.1.0"

ENV_CHECKPOINT = "FP_ADAPTER_VISION_CHECKPOINT"
SHIPPED = Path(__file__).resolve().parent / "checkpoints"


def checkpoint_for(task: str, options, plugin_dir: Path | None = None) -> Path:
    """The checkpoint directory to load: ``options["checkpoint"]`` (relative to the working
    directory), ``$FP_ADAPTER_VISION_CHECKPOINT``, or the shipped one for ``task``."""
    from fp_adapter.learning.vision_policy import shipped_checkpoint

    return shipped_checkpoint(task, options, "vision_global", ENV_CHECKPOINT, SHIPPED,
                              "fp-adapter train-global DEMOS --out DIR")


@hookimpl
def fp_register_global_policies(register) -> None:
    def factory(ctx):
        from fp_adapter.learning.vision_policy import VisionGlobalPolicy

        return VisionGlobalPolicy.from_checkpoint(checkpoint_for(ctx.task, ctx.options))

    register("vision-global", factory,
             description="learned vision-only policy (camera images + TCP pose -> 1 s chunk of "
                         "absolute TCP poses), stands in for RISE-2; phi = penultimate feature")
