"""How every reported penetration figure is measured, named once (:data:`MEASUREMENT`).

The service's answers and the tables of ``sqpd eval`` use the same measurement, so a ratio means
the same everywhere. The computation itself is :mod:`sqpd.models.penetration` (torch, any pose)
and :mod:`sqpd.models.measure_kernel` (compiled, upright objects: the tabletop case).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

from sqpd.models.configs import UPRIGHT_SNAP, Distance

if TYPE_CHECKING:
    from sqpd.models.penetration import PenetrationReport
    from sqpd.models.scene import SceneBatch


@dataclass(frozen=True)
class PenetrationMeasure:
    """How every reported penetration figure is measured: the service's answers and the tables of
    ``sqpd eval`` use the same one (:data:`MEASUREMENT`), so a ratio means the same everywhere.

    Attributes:
        voxel_size: voxel edge of the object-centric voxels, metres. The ratio's error grows with
            it: within 1e-4 of the exact ratio at 1 mm, up to a third high for a 5 mm-deep
            contact at 2 mm, more at 5 mm (a coarse count). Compiled, a 4-object scene costs
            about 0.4 ms at 2 mm on one thread (torch: 18–57 ms), so 2 mm is the default.
        distance: the depth measure of ``max_depth``, fixed here rather than taken from the
            repulsion's own setting, so the figure does not change with the algorithm's choice.
        upright_snap: metres: the compiled measurement takes objects tilted by θ with
            θ ‖a‖ ≤ this as upright (their surfaces move by at most that, a twentieth of a
            2 mm voxel by default, :data:`~sqpd.models.configs.UPRIGHT_SNAP`); more tilted
            ones go to the torch measurement.
    """

    voxel_size: float = 0.002
    distance: Distance = "normalized"
    upright_snap: float = UPRIGHT_SNAP

    def __post_init__(self) -> None:
        if not self.voxel_size > 0:
            raise ValueError(f"voxel_size must be positive, got {self.voxel_size}")
        if not self.upright_snap >= 0:
            raise ValueError(f"upright_snap must be non-negative, got {self.upright_snap}")
        if self.distance not in ("radial", "normalized"):
            raise ValueError(f"distance must be 'radial' or 'normalized', got {self.distance!r}")

    def __call__(self, scene: SceneBatch) -> PenetrationReport:
        """The per-object report of ``scene``: compiled
        (:func:`~sqpd.models.measure_kernel.measure_upright`) where every object is upright,
        or tilted within ``upright_snap``, else
        :func:`~sqpd.models.penetration.measure_penetration` (torch; the same figures)."""
        # Imported here so that this module, which the service settings hold, needs no torch.
        from sqpd.models.measure_kernel import measure_upright
        from sqpd.models.penetration import measure_penetration

        report = measure_upright(scene, self.voxel_size, self.distance, self.upright_snap)
        if report is None:
            report = measure_penetration(scene, self.voxel_size, self.distance)
        return report


#: The measurement of every reported penetration ratio and depth (service and evaluation).
MEASUREMENT = PenetrationMeasure()
