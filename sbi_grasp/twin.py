r"""A physics twin of the observed scene, to try a planner's candidates in before executing one.

The occupancy network completes the observed cloud into shapes (what the collision check's
occupancy term reads, :data:`sbi_grasp.collision.OccupancyQuery`). :func:`twin_scene` turns them
into a scene the simulator can grasp in:

* the occupancy probability is evaluated on a grid of ``voxel``-sized cells over the workspace
  above the table, and the cells at ``threshold`` or more are split into 6-connected components
  (one per object, or one per heap of touching objects);
* each component of at least ``min_voxels`` cells, with the cloud points that fall in its cells,
  becomes one rigid body: the convex hull of its cells' corners (the whole cells, so that the
  twin covers what the network completes rather than the cells' centres, up to half a cell
  short of it; lifted 1 mm above the table) and of those points, of mass ``density`` × hull
  volume and the benchmark's object friction; a table box lies under them.

:class:`TwinCheckedPlanner` wraps a planner (usually the collision-checked MAP planner): it
builds the twin of each view in a world of its own, executes every candidate there with the
benchmark's hand dynamics (strict contact: a touch on the approach fails), and returns the
candidates that lifted a body in the twin first, in the planner's order, then the others. What
the twin knows is only what the planner knows: the cloud and the completed shapes; masses are a
guess from the volume, and a concave object is filled to its hull.
"""

from __future__ import annotations

import time
from typing import Any

import numpy as np

from sbi_grasp.collision import OccupancyQuery, carried_facts
from sbi_grasp.geometry import TABLE_HEIGHT, WORKSPACE_SIZE

__all__ = ["twin_scene", "TwinCheckedPlanner", "TWIN_DENSITY", "TWIN_VOXEL",
           "TWIN_SETTLE_STEPS"]

#: Defaults of the twin: cell size (m) and density (kg/m³) of the completed shapes.
TWIN_VOXEL, TWIN_DENSITY = 0.0075, 500.0
#: Physics steps the twin's bodies settle for before the grasps (they start on their cells).
TWIN_SETTLE_STEPS = 60


def twin_scene(world, occupancy: OccupancyQuery, points: Any, *, voxel: float = TWIN_VOXEL,
               threshold: float = 0.5, density: float = TWIN_DENSITY, min_voxels: int = 8,
               friction: float | None = None) -> list[int]:
    """Add the table and the completed shapes of ``points`` to ``world`` (module notes).

    Args:
        world: an empty :class:`~sbi_grasp.sim.world.World`.
        occupancy: ``(cloud, queries (Q, 3)) -> (Q,)`` occupancy probabilities.
        points: the cloud ``(M, 3)`` in F_S.
        voxel: cell size of the grid (m).
        threshold: occupancy probability from which a cell is occupied.
        density: mass per hull volume (kg/m³).
        min_voxels: components with fewer cells are left out (specks).
        friction: lateral friction of the bodies (default: the benchmark's object friction).

    Returns:
        The body ids of the completed shapes (the table is not among them).
    """
    from scipy import ndimage
    from scipy.spatial import ConvexHull, QhullError

    from sbi_grasp.sim.scene import VGN_DYNAMICS, _add_table

    if not (np.isfinite(voxel) and 0.002 <= voxel <= 0.03):
        raise ValueError(f"voxel must be a cell size in [0.002, 0.03] m, got {voxel}")
    if not (np.isfinite(density) and density > 0):
        raise ValueError(f"density must be positive, got {density}")
    if not 0 < threshold < 1:
        raise ValueError(f"threshold must be in (0, 1), got {threshold}")
    P = np.asarray(points, dtype=np.float64)
    if P.ndim != 2 or P.shape[1] != 3 or not np.isfinite(P).all():
        raise ValueError(f"points must be a finite (M, 3) array, got shape {P.shape}")
    friction = VGN_DYNAMICS["object_lateral_friction"] if friction is None else friction
    p = world.p
    _add_table(world, (0.0, 0.0, 0.0))  # the scenes' table at its nominal pose

    n = int(round(WORKSPACE_SIZE / voxel))
    nz = int(round((WORKSPACE_SIZE - TABLE_HEIGHT) / voxel))
    axis = (np.arange(n) + 0.5) * voxel
    up = TABLE_HEIGHT + (np.arange(nz) + 0.5) * voxel
    grid = np.stack(np.meshgrid(axis, axis, up, indexing="ij"), -1).reshape(-1, 3)
    prob = np.asarray(occupancy(P, grid), dtype=np.float64).reshape(n, n, nz)
    labels, count = ndimage.label(prob >= threshold)
    cell = np.floor((P - [0.0, 0.0, TABLE_HEIGHT]) / voxel).astype(int)
    inside = ((cell >= 0) & (cell < [n, n, nz])).all(-1)
    point_label = np.zeros(len(P), dtype=int)
    point_label[inside] = labels[tuple(cell[inside].T)]
    corners = np.stack(np.meshgrid([-0.5, 0.5], [-0.5, 0.5], [-0.5, 0.5], indexing="ij"),
                       -1).reshape(-1, 3) * voxel
    bodies = []
    for c in range(1, count + 1):
        cells = np.argwhere(labels == c)
        if len(cells) < min_voxels:
            continue
        centres = np.stack([axis[cells[:, 0]], axis[cells[:, 1]], up[cells[:, 2]]], -1)
        cover = (centres[:, None] + corners[None]).reshape(-1, 3)
        cover[:, 2] = np.maximum(cover[:, 2], TABLE_HEIGHT + 0.001)  # not into the table
        verts = np.concatenate([cover, P[point_label == c]])
        try:
            hull = ConvexHull(verts)
        except QhullError:  # flat or degenerate: nothing to grasp in it
            continue
        verts = verts[hull.vertices]
        centre = verts.mean(0)
        shape = p.createCollisionShape(p.GEOM_MESH, vertices=(verts - centre).tolist())
        body = p.createMultiBody(baseMass=max(0.01, density * hull.volume),
                                 baseCollisionShapeIndex=shape, basePosition=centre.tolist())
        p.changeDynamics(body, -1, lateralFriction=friction)
        bodies.append(body)
    return bodies


class TwinCheckedPlanner:
    """A planner whose candidates that lift something in the view's twin go first.

    Args:
        planner: a planner (``plan(points, rng) -> (K, 7)`` ranked best first).
        occupancy: the occupancy query; ``None`` takes the planner's ``occupancy_probability``
            or, for a wrapped planner (the collision check), its ``occupancy``.
        voxel, density: of :func:`twin_scene`.
        max_candidates: the first candidates tried in the twin (the rest keep their place).
        dynamics: the hand's ``finger_force``, ``lateral_friction`` and ``spinning_friction``
            in the twin (default: the benchmark's, ``sbi_grasp.sim.scene.VGN_GRASP_DYNAMICS``).

    Attributes:
        last: of the last plan, ``twin_success`` (bool per tried candidate, in the planner's
            order), ``twin_bodies`` (completed shapes in the twin), ``twin_lifts`` (candidates
            that lifted one), ``chosen_twin`` (whether the first returned one did),
            ``twin_pick`` (its place in the planner's order) and ``twin_seconds``, plus the
            wrapped planner's own ``last`` scalars but those about its first choice.
    """

    def __init__(self, planner: Any, occupancy: OccupancyQuery | None = None, *,
                 voxel: float = TWIN_VOXEL, density: float = TWIN_DENSITY,
                 max_candidates: int = 20, dynamics: dict | None = None) -> None:
        from sbi_grasp.sim.scene import VGN_GRASP_DYNAMICS

        if occupancy is None:
            occupancy = (getattr(planner, "occupancy_probability", None)
                         or getattr(planner, "occupancy", None))
        if not callable(occupancy):
            raise ValueError(f"planner {getattr(planner, 'name', planner)!r} offers no "
                             "occupancy query; pass one: the twin is built from it")
        if isinstance(max_candidates, bool) or not isinstance(max_candidates, int) \
                or max_candidates < 1:
            raise ValueError(f"max_candidates must be a positive int, got {max_candidates!r}")
        if not (np.isfinite(density) and density > 0):
            raise ValueError(f"density must be positive, got {density}")
        self.planner, self.occupancy = planner, occupancy
        self.voxel, self.density, self.max_candidates = float(voxel), float(density), max_candidates
        self.dynamics = dict(dynamics or VGN_GRASP_DYNAMICS)
        self.name = f"{getattr(planner, 'name', type(planner).__name__)} + twin"
        self.last: dict = {}

    def plan(self, points: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        from sbi_grasp.sim.gripper import GraspSimulator
        from sbi_grasp.sim.world import World

        grasps = np.asarray(self.planner.plan(points, rng))
        self.last = carried_facts(getattr(self.planner, "last", {}))
        if len(grasps) == 0:
            return grasps
        t0 = time.perf_counter()
        tried = grasps[:self.max_candidates]
        with World() as world:
            bodies = twin_scene(world, self.occupancy, points, voxel=self.voxel,
                                density=self.density)
            if bodies:
                world.step(TWIN_SETTLE_STEPS)
                lifted = GraspSimulator(world).execute(tried, bodies, allow_contact=False,
                                                       **self.dynamics).success.astype(bool)
            else:
                lifted = np.zeros(len(tried), dtype=bool)
        ok = np.zeros(len(grasps), dtype=bool)
        ok[:len(tried)] = lifted
        order = np.concatenate([np.flatnonzero(ok), np.flatnonzero(~ok)])
        self.last.update(twin_success=lifted, twin_bodies=len(bodies),
                         twin_lifts=int(lifted.sum()), chosen_twin=bool(ok[order[0]]),
                         twin_pick=int(order[0]),
                         twin_seconds=time.perf_counter() - t0)
        return grasps[order]

    def close(self) -> None:
        close = getattr(self.planner, "close", None)
        if close is not None:
            close()
