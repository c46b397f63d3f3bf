"""A per-request work budget, checked before the model runs (422 ``work_budget`` beyond it).

The estimate is what the voxel stages cost: every step (a push, or the one repulsion of
``repulse``) measures each object's voxels against each other object, so

    work = steps × Σ_i voxels_i × (objects − 1),   voxels_i = 8·a1·a2·a3 / voxel³

with the measurement's voxel edge (2 mm by default). GT requests are checked when they are
validated (before they are queued); R-path requests once their objects are recognised, before
the dynamics and the repulsion run. The default budget (setting ``max_work``) passes a rollout
of 32 pushes on 16 tabletop objects of 6 cm and refuses 16 large objects piled on each other
over a few pushes (6 s per push here).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

from sqpd.service.errors import RequestError, invalid

#: The default budget, voxel pairs (see the module docstring).
DEFAULT_MAX_WORK = 4e8


def estimate(sizes: Sequence[Sequence[float]], steps: int, voxel: float) -> float:
    """The work of ``steps`` steps on objects of half-lengths ``sizes`` (metres) at ``voxel``
    metres, in voxel pairs."""
    voxels = sum(8.0 * math.prod(size) for size in sizes) / voxel**3
    return steps * voxels * max(len(sizes) - 1, 0)


def check(
    sizes: Sequence[Sequence[float]], steps: int, voxel: float, budget: float, field: str
) -> RequestError | None:
    """A 422 naming ``field`` and the rule ``work_budget`` when the work is over ``budget``."""
    work = estimate(sizes, steps, voxel)
    if work <= budget:
        return None
    return invalid(
        field, "work_budget",
        f"the request needs about {work:.3g} voxel pairs of work ({steps} steps × the "
        f"objects' voxels at {voxel:g} m × (objects − 1) = {len(sizes) - 1}), more than the "
        f"budget of {budget:.3g} (setting max_work): fewer pushes, objects or overlap",
    )  # fmt: skip


__all__ = ["DEFAULT_MAX_WORK", "check", "estimate"]
