"""The runtime (paper IV-B/C and the execution layer): the 1 kHz hybrid force-position controller,
the robot interface, the dual-policy scheduler with its router, chunk merging (DTW alignment) and
planning, and the protocols of the policies it runs. Nothing here imports a simulator."""
