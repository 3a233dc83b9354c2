"""Evaluation (paper VI): the run spec and builder, rollouts of a trial, ``fp-adapter eval`` and
``wrap``, typed results, the paper-style report, plots, videos, smoothness metrics, the scheduler
replay and the timing benchmarks."""
