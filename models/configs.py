"""Torch-free settings of the learning core: what :mod:`sqpd.service.settings` validates at start
without importing torch (so a refused start is over in well under a second). Metres, radians.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

Distance = Literal["radial", "normalized"]
"""How δ_p measures depth: the thesis's radial distance (eq. 2.1.3) or
:func:`~sqpd.models.geometry.normalized_distance` (its first-order Euclidean correction)."""

#: Default distance between surface samples, metres: the deepest point of a box-like contact
#: is a corner, an edge or a face, all sampled exactly; between samples on a curved face the
#: depth is missed by at most ~spacing² / (8 · radius), a few µm for 2 cm radii.
SURFACE_SPACING = 0.002

#: The surface stage's coarse samples: every COARSE_STRIDE-th row and column of each face's
#: grid, its last row and column included (so every corner), a quarter of the samples
#: at 2. A scene takes its steps on them until they are within the tolerance, then goes on with
#: every sample, on which it stops: the same final check, on 1/COARSE_STRIDE² of the work per
#: coarse step. At 2 a seen 4-object scene takes 1.04–1.08 ms instead of 1.41–1.47, the motion
#: within 0.3 %, the depth left p99 (1 mm voxels) 0.86 mm instead of 0.81 (session 8,
#: bench/RESULTS.md); 3 and 4 were 5–10 % faster still, their deepest voxel up to 0.94 mm.
#: 1: every sample from the first step.
COARSE_STRIDE = 2

#: How far, metres, treating a near-upright object as upright may move its surface: an object
#: whose z-axis is tilted by θ from ±e_z is handed to the compiled (upright) kernels as the nearest
#: upright pose (the tilt swung away about the horizontal axis z × e_z, its yaw kept) when
#: θ · ‖a‖ ≤ this; a point of it lies within ‖a‖ of its centre, so none moves by more. 0.1 mm:
#: a tenth of the repulsion's default tolerance and a twentieth of the measurement's 2 mm voxels.
#: For the largest object the service accepts (‖a‖ = √3 · 0.3 m = 0.52 m) that is a tilt of
#: 0.19 mrad, for a training-size object (‖a‖ ≈ 9 cm) 1.1 mrad; MuJoCo's settled poses are
#: tilted by ~0.01–0.02 mrad. Only the geometry seen by the kernels changes: every answer keeps
#: the input's tilt (offsets are applied to the input poses). 0 snaps nothing.
UPRIGHT_SNAP = 1e-4

Stopping = Literal["surface", "voxel"]
"""When a scene counts as separated: on the surface samples (default) or on the voxel centres
(the thesis)."""


@dataclass(frozen=True)
class RepulsionConfig:
    """Settings of the repulsion module; the defaults are the measured choices (bench/RESULTS.md).

    Attributes:
        voxel_size: voxel edge d of the object-centric voxels, metres.
        step_weight: ε, the gradient step weight, in 1/m² for translation (V is in m⁴, its
            gradient in m³, a step in m).
        balance: initial β in (−1, 1); (1 + β) scales translation steps, (1 − β) yaw steps.
        tolerance: the deepest penetration left when a scene counts as separated, metres:
            measured on the surface samples (``stopping="surface"``) or on the voxel centres
            (``stopping="voxel"``, δ_p,eps of the thesis, 0.5 cm there).
        max_iterations: cap on gradient steps per scene.
        max_translation_step: largest translation of one object in one step, metres, or None.
            Contacts with large areas have large gradients; the cap keeps a fixed ε from
            throwing such objects far past the point where they separate.
        max_rotation_step: largest yaw change of one object in one step, radians, or None.
        distance: the depth measure of δ_p: ``"radial"`` is the thesis's eq. 2.1.3;
            ``"normalized"`` corrects it by the angle between ray and surface normal, which
            makes it close to the Euclidean depth (see ``geometry.normalized_distance``).
        stopping: ``"surface"``: the voxel loop, then the separation on the surfaces to
            ``tolerance``; ``"voxel"``: the thesis's rule, the voxel loop to ``tolerance``.
        coarse_tolerance: with ``stopping="surface"``, the deepest voxel penetration at which
            the voxel loop hands over to the surface stage, metres.
        surface_spacing: distance between surface samples, metres.
        coarse_stride: the surface stage's first steps run on every ``coarse_stride``-th
            sample row and column of each face (corners included) until those are
            within the tolerance, then on every sample (:data:`COARSE_STRIDE`); 1: every
            sample throughout.
        refine_iterations: cap on the surface stage's steps per scene.
        upright_snap: the surface motion, metres, up to which a near-upright object is treated
            as upright by the compiled kernels (:data:`UPRIGHT_SNAP`, its default).
    """

    voxel_size: float = 0.005
    step_weight: float = 200.0
    balance: float = 1e-10
    tolerance: float = 0.001
    max_iterations: int = 50
    max_translation_step: float | None = 0.005
    max_rotation_step: float | None = 0.2
    distance: Distance = "normalized"
    stopping: Stopping = "surface"
    coarse_tolerance: float = 0.005
    surface_spacing: float = SURFACE_SPACING
    coarse_stride: int = COARSE_STRIDE
    refine_iterations: int = 30
    upright_snap: float = UPRIGHT_SNAP

    def __post_init__(self) -> None:
        if not self.voxel_size > 0:
            raise ValueError(f"voxel_size must be positive, got {self.voxel_size}")
        if not self.step_weight > 0:
            raise ValueError(f"step_weight must be positive, got {self.step_weight}")
        if not -1.0 < self.balance < 1.0:
            raise ValueError(f"balance must lie in (-1, 1), got {self.balance}")
        for name in ("tolerance", "coarse_tolerance", "upright_snap"):
            if not getattr(self, name) >= 0:
                raise ValueError(f"{name} must be non-negative, got {getattr(self, name)}")
        if not self.surface_spacing > 0:
            raise ValueError(f"surface_spacing must be positive, got {self.surface_spacing}")
        stride = self.coarse_stride
        if isinstance(stride, bool) or not isinstance(stride, int) or stride < 1:
            raise ValueError(f"coarse_stride must be an int >= 1, got {stride!r}")
        for name in ("max_iterations", "refine_iterations"):
            if getattr(self, name) < 0:
                raise ValueError(f"{name} must be >= 0, got {getattr(self, name)}")
        if self.stopping not in ("surface", "voxel"):
            raise ValueError(f"stopping must be 'surface' or 'voxel', got {self.stopping!r}")
        if self.distance not in ("radial", "normalized"):
            raise ValueError(f"distance must be 'radial' or 'normalized', got {self.distance!r}")
        for name in ("max_translation_step", "max_rotation_step"):
            value = getattr(self, name)
            if value is not None and not value > 0:
                raise ValueError(f"{name} must be positive or None, got {value}")
