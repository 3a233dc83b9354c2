"""Learned vision + force global policy (the paper's naive force-fusion baseline), for
``fp-adapter wrap``.

The vision-only policy of ``plugins/vision_global.py`` with a wrench-history input: the last 1 s
of the 1 kHz F/T stream resampled to the policy's 10 Hz (ten 0.1 s bin means, normalised),
through an MLP concatenated with the image and pose features
(``fp_adapter.learning.force_global_policy``). Output: a 1 s chunk of absolute TCP poses, position
control only, executed through the scheduler like every global policy. Train it on demonstrations with::

    fp-adapter collect --task push-and-flip --episodes 40 --image-size 64 --out demos/flip64
    fp-adapter train-global demos/flip64 --model vision-force --out checkpoints/vision_force_flip

and run it with ``fp-adapter wrap plugins/vision_force_global.py --task flip --option
checkpoint=checkpoints/vision_force_flip``. Without ``--option checkpoint=...`` it uses
``$FP_ADAPTER_VISION_FORCE_CHECKPOINT``, else the checkpoint shipped next to this file for the
task (``checkpoints/vision_force_global_<task>/``). ``--option zero_force=true`` replaces the
force input by zeros (the ablation: does the policy use force at all).
"""

from __future__ import annotations

from pathlib import Path

from fp_adapter.plugins.hookspecs import hookimpl

__version__ = "0.1.0"

ENV_CHECKPOINT = "FP_ADAPTER_VISION_FORCE_CHECKPOINT"
SHIPPED = Path(__file__).resolve().parent / "checkpoints"


@hookimpl
def fp_register_global_policies(register) -> None:
    def factory(ctx):
        from fp_adapter.learning.force_global_policy import make_plugin_policy

        return make_plugin_policy(ctx, "vision-force", "vision_force_global", ENV_CHECKPOINT,
                                  SHIPPED)

    register("vision-force-global", factory,
             description="learned vision + wrench-history policy (global image, TCP pose, last "
                         "1 s of the wrench at 10 Hz -> 1 s chunk of absolute TCP poses): the "
                         "naive force-fusion baseline; options checkpoint, zero_force")
