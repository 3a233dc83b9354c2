"""Layout-seed ranges: demonstrations, validation (model selection) and test (reported figures).

Every task draws its layout (object poses, stiffness, friction, ...) from ``reset(seed)``, so a seed
*is* a layout. Keeping the three uses in disjoint ranges is what makes a closed-loop figure a
held-out figure: no training or selection step ever saw a test layout.

* demonstrations: ``[0, 10000)`` (``fp-adapter collect`` starts at 0);
* validation, closed-loop model selection: ``[10000, 20000)``;
* test, every reported figure (``fp-adapter eval`` and ``wrap`` start at 20000): ``[20000, ∞)``.
"""

from __future__ import annotations

import os
from collections.abc import Iterable, Mapping, Sequence

__all__ = ["DEMO_SEEDS", "VALIDATION_SEEDS", "TEST_SEED_START", "seed_role", "overlap",
           "episode_seeds", "overlap_warning"]

DEMO_SEEDS = range(0, 10000)
VALIDATION_SEEDS = range(10000, 20000)
TEST_SEED_START = 20000


def seed_role(seed: int) -> str:
    """``"demo"``, ``"validation"`` or ``"test"``: the range ``seed`` falls in (negative seeds are
    treated as demonstration seeds: they are not held out)."""
    if seed >= TEST_SEED_START:
        return "test"
    if seed in VALIDATION_SEEDS:
        return "validation"
    return "demo"


def overlap(a: Iterable[int], b: Iterable[int]) -> list[int]:
    """The sorted seeds that occur in both ``a`` and ``b``."""
    return sorted(set(int(s) for s in a) & set(int(s) for s in b))


def episode_seeds(paths: Iterable[str | os.PathLike]) -> list[int]:
    """The sorted layout seeds of the episode files ``paths`` (the root attribute ``seed`` every
    episode carries, see :mod:`fp_adapter.data.schema`); a file without one is a
    ``ValueError`` naming it."""
    import h5py

    out = set()
    for p in paths:
        with h5py.File(p, "r") as f:
            if "seed" not in f.attrs:
                raise ValueError(f"{p}: episode has no 'seed' attribute")
            out.add(int(f.attrs["seed"]))
    return sorted(out)


def _ranges(seeds: list[int]) -> str:
    """``[0, 1, 2, 5]`` -> ``"0-2, 5"`` (``seeds`` sorted)."""
    runs: list[list[int]] = []
    for s in seeds:
        if runs and s == runs[-1][1] + 1:
            runs[-1][1] = s
        else:
            runs.append([s, s])
    return ", ".join(str(a) if a == b else f"{a}-{b}" for a, b in runs)


def overlap_warning(eval_seeds: Iterable[int],
                    demo_seeds: Mapping[str, Sequence[int] | None]) -> str | None:
    """A one-line warning when the evaluation seeds ``eval_seeds`` are not held out, else None.

    ``demo_seeds`` maps each trained component in use (``"local policy ckpt/x"``, ``"global
    policy y"``) to the seeds of its training demonstrations, or None when it does not record
    them. Recorded seeds are compared exactly; for a component without recorded seeds, any
    evaluation seed in :data:`DEMO_SEEDS` is reported."""
    ev = sorted(set(int(s) for s in eval_seeds))
    found = []
    unknown = []
    for name, seeds in demo_seeds.items():
        if seeds is None:
            unknown.append(name)
            continue
        common = overlap(ev, seeds)
        if common:
            found.append(f"{_ranges(common)} (demonstrations of the {name})")
    if unknown:
        in_demo = [s for s in ev if s in DEMO_SEEDS]
        if in_demo:
            found.append(f"{_ranges(in_demo)} (the demonstration range {DEMO_SEEDS.start}-"
                         f"{DEMO_SEEDS.stop - 1}; the {', '.join(unknown)} records no training "
                         f"seeds)")
    if not found:
        return None
    return (f"evaluation seeds overlap training layouts: {'; '.join(found)}: these figures are "
            f"not held out; use seeds >= {TEST_SEED_START} (--seed)")
