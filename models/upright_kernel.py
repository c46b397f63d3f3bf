"""Both stages of :func:`~sqpd.models.repulsion.repulse` (``stopping="surface"``) in one
compiled call, for scenes whose objects are all upright.

The batch is packed once (:func:`~sqpd.models.repulsion_kernel._pack`), then every scene runs
the voxel loop (:mod:`~sqpd.models.repulsion_kernel`) to the coarse tolerance and the surface
separation (:mod:`~sqpd.models.refinement_kernel`) to its tolerance, in one compiled function:
the surface stage goes on from the voxel loop's offsets in float64, where the two separate
calls rounded the poses to the scene's dtype and packed them again in between. The result is
the torch path's (``repulsion._repulse_analytic``, then ``refinement.separate``) up to float
rounding (tests, float64). Metres, radians, world frame.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import numba
import numpy as np
from torch import Tensor

from sqpd.models import refinement_kernel as surface
from sqpd.models import repulsion_kernel as voxel
from sqpd.models.depth_kernel import F64, I64, Flags, _jit
from sqpd.models.repulsion_kernel import _Loop, _Objects
from sqpd.models.scene import SceneBatch

if TYPE_CHECKING:
    from sqpd.models.configs import RepulsionConfig
    from sqpd.models.repulsion_loop import RepulsionResult

#: From this many scenes on (and with more than one numba thread) a batch runs in parallel over
#: scenes (the surface stage's threshold: a scene costs ~0.2–1 ms).
PARALLEL_MIN_SCENES = surface.PARALLEL_MIN_SCENES


@_jit()
def _both_stages(
    b: int,
    objects: _Objects,
    samples: surface._Samples,
    coarse: voxel._Settings,
    fine: surface._SurfaceSettings,
    voxel_loop: _Loop,
    surface_loop: _Loop,
    hessian: F64,
) -> None:
    """Scene b: the voxel loop, then the surface separation from where it left the objects
    (both loops share the poses and offsets; each keeps its own per-scene records)."""
    voxel._repulse_scene(b, objects, coarse, voxel_loop)
    surface._separate_scene(b, objects, samples, fine, surface_loop, hessian)


@_jit()
def _both_stages_of_every_scene(
    objects: _Objects,
    grids: Any,
    faces: Any,
    blocks: Any,
    patches: Any,
    shape_of: I64,
    missing: Flags,
    coarse: voxel._Settings,
    fine: surface._SurfaceSettings,
    voxel_loop: _Loop,
    surface_loop: _Loop,
    hessian: F64,
    parallel: bool,
) -> None:
    """:func:`_both_stages` of every scene, one after the other or in parallel.

    The entry point takes the samples' fields one by one (``*samples``) and makes the named
    tuple here: a named tuple holding numba lists is typed field by field in Python on every
    call (~30 µs), each list alone in the dispatcher's C code (~1 µs); and here, not in the
    parallel loop's function, whose outlined body cannot name the class."""
    samples = surface._Samples(grids, faces, blocks, patches, shape_of, missing)
    if parallel:
        _scenes_in_parallel(objects, samples, coarse, fine, voxel_loop, surface_loop, hessian)
        return
    for b in range(objects.object_of.shape[0]):
        _both_stages(b, objects, samples, coarse, fine, voxel_loop, surface_loop, hessian)


@_jit(parallel=True)
def _scenes_in_parallel(
    objects: _Objects,
    samples: surface._Samples,
    coarse: voxel._Settings,
    fine: surface._SurfaceSettings,
    voxel_loop: _Loop,
    surface_loop: _Loop,
    hessian: F64,
) -> None:
    for b in numba.prange(objects.object_of.shape[0]):
        _both_stages(b, objects, samples, coarse, fine, voxel_loop, surface_loop, hessian)


def repulse_upright_surface(
    scene: SceneBatch,
    config: RepulsionConfig,
    beta: float,
    coarse_tolerance: Tensor,
    tolerance: Tensor,
    stop: Flags | None = None,
) -> RepulsionResult | None:
    """:func:`~sqpd.models.repulsion.repulse` with ``stopping="surface"``, without a graph,
    compiled, for upright scenes.

    Args:
        scene: B scenes of up to N objects, world frame (metres; quaternions x, y, z, w), of
            any float dtype: the loops run in float64, their offsets are applied to the input
            poses in the scene's dtype.
        config: the repulsion settings. beta: β (clamped to [−0.999, 0.999]).
        coarse_tolerance: (B,) where each scene's voxel loop hands over, metres.
        tolerance: (B,) the deepest surface penetration each scene accepts, metres.
        stop: a (1,) bool stop flag (:func:`sqpd.models.deadline.flag_of`): once another
            thread sets it both loops end before their next step and the result is partial
            (the caller checks the flag and drops it). None: never stops early.

    Returns:
        The result of both stages (iterations: both stages' steps; converged, max_depth: the
        surface stage's; initial_max_depth: the voxel loop's), or None when an object is tilted
        (its z-axis is not ±e_z) by more than ``config.upright_snap`` allows: the caller then
        takes the torch path. Objects tilted less are repulsed upright (their surfaces moved by
        at most ``upright_snap``; the depths are those of the upright shapes), and the answer
        keeps their tilt (the offsets are applied to the input poses).
    """
    b = scene.num_scenes
    for name, values in (("coarse_tolerance", coarse_tolerance), ("tolerance", tolerance)):
        if tuple(values.shape) != (b,):
            raise ValueError(f"{name} must have shape ({b},), got {tuple(values.shape)}")
    if not scene.mask.numpy().any():
        return voxel._nothing_to_do(scene)
    packed = voxel._pack(scene, config.voxel_size, config.upright_snap)
    if packed is None:
        return None
    beta = min(max(float(beta), -0.999), 0.999)
    coarse = voxel.voxel_settings(config, beta, coarse_tolerance, stop)
    fine = surface.surface_settings(
        tolerance,
        distance=config.distance,
        iterations=config.refine_iterations,
        balance=beta,
        max_translation_step=config.max_translation_step,
        max_rotation_step=config.max_rotation_step,
        stop=coarse.stop,
        coarse_stride=config.coarse_stride,
    )
    objects = packed.objects
    m = packed.scene.shape[0]
    parallel = b >= PARALLEL_MIN_SCENES and numba.get_num_threads() > 1

    def run(samples: surface._Samples) -> tuple[_Loop, _Loop]:
        voxel_loop = voxel._new_loop(m, b)
        surface_loop = voxel_loop._replace(
            iterations=np.zeros(b, dtype=np.int64),
            converged=np.zeros(b, dtype=np.bool_),
            depth=np.zeros(b),
            initial_depth=np.zeros(b),
        )
        _both_stages_of_every_scene(
            objects, *samples, coarse, fine, voxel_loop, surface_loop, np.empty((m, 3, 3)),
            parallel,
        )  # fmt: skip
        return voxel_loop, surface_loop

    voxel_loop, surface_loop = surface.with_samples(objects, config.surface_spacing, run)
    return voxel.result_of(
        scene,
        packed,
        voxel_loop,
        voxel_loop.iterations + surface_loop.iterations,
        surface_loop.converged,
        surface_loop.depth,
        voxel_loop.initial_depth,
    )
