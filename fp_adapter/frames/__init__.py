"""Interaction frames and control structure (paper III and IV-A): frame recovery from twist and
wrench, task modes, the power source, the labelling of demonstrations and the recovery baselines."""
