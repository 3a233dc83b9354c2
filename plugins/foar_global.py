"""Learned FoAR-style global policy (force gated by a contact-phase predictor), for
``fp-adapter wrap``.

The vision + wrench-history policy of ``plugins/vision_force_global.py`` with the force features
multiplied by a predicted contact probability (after FoAR, He et al. 2024): a small head on the
image and pose features predicts whether the tool is in contact now or within the chunk, trained
on labels from a force threshold (1 N on the demos' 1 kHz force norm), so force reaches the chunk
only where contact is predicted (``fp_adapter.learning.force_global_policy``). Output: a 1 s chunk of
absolute TCP poses, position control only, executed through the scheduler. Train it with::

    fp-adapter train-global demos/flip64 --model foar --out checkpoints/foar_flip

and run it with ``fp-adapter wrap plugins/foar_global.py --task flip --option
checkpoint=checkpoints/foar_flip``. Without ``--option checkpoint=...`` it uses
``$FP_ADAPTER_FOAR_CHECKPOINT``, else the checkpoint shipped next to this file for the task
(``checkpoints/foar_global_<task>/``). ``--option zero_force=true`` replaces the force input by
zeros (the ablation).
"""

from __future__ import annotations

from pathlib import Path

from fp_adapter.plugins.hookspecs import hookimpl

__version__ = "0.1.0"

ENV_CHECKPOINT = "FP_ADAPTER_FOAR_CHECKPOINT"
SHIPPED = Path(__file__).resolve().parent / "checkpoints"


@hookimpl
def fp_register_global_policies(register) -> None:
    def factory(ctx):
        from fp_adapter.learning.force_global_policy import make_plugin_policy

        return make_plugin_policy(ctx, "foar", "foar_global", ENV_CHECKPOINT, SHIPPED)

    register("foar-global", factory,
             description="learned FoAR-style policy: vision + wrench history, the force "
                         "features gated by a predicted contact probability -> 1 s chunk of "
                         "absolute TCP poses; options checkpoint, zero_force")
