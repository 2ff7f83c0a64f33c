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

A planner's twin check (:class:`inference.pipeline.TwinCheck`, the preset key ``twin_check``)
builds the twin of each view in a world of its own, executes its first passed candidates there
with the benchmark's hand dynamics (strict contact: a touch on the approach fails), and fails
those that lift no body in the twin. What
the twin knows is only what the planner knows: the cloud and the completed shapes; masses are a
guess from the volume, and a concave object is filled to its hull.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from sbi_grasp.collision import OccupancyQuery
from sbi_grasp.geometry import TABLE_HEIGHT, WORKSPACE_SIZE

__all__ = ["twin_scene", "TWIN_DENSITY", "TWIN_VOXEL", "TWIN_SETTLE_STEPS"]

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

    from sbi_grasp.sim.scene import VGN_DYNAMICS, add_table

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
    add_table(world, (0.0, 0.0, 0.0))  # the scenes' table at its nominal pose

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
