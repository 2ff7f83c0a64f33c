"""The physics twin of a view: its bodies from completed shapes (real pybullet); the pipeline's
twin check is tested in tests/inference/test_pipeline.py."""

from __future__ import annotations

import numpy as np
import pytest

from sbi_grasp.geometry import TABLE_HEIGHT
from sbi_grasp.sim.world import World
from sbi_grasp.twin import twin_scene

HALF = np.array([0.02, 0.02, 0.03])  # the shared block_scene fixture's block
CENTRE = np.array([0.15, 0.15, TABLE_HEIGHT + HALF[2]])


def _block_occupancy(_, queries):
    """The block itself: what a perfect occupancy network completes."""
    return (np.abs(np.asarray(queries) - CENTRE) <= HALF).all(-1).astype(float)


def test_the_twin_holds_the_completed_block(block_scene):
    cloud = block_scene.cloud
    with World() as twin:
        bodies = twin_scene(twin, _block_occupancy, cloud, density=500.0)
        assert len(bodies) == 1
        lo, hi = (np.array(v) for v in twin.p.getAABB(bodies[0]))
        # The whole cells whose centres lie in the block, and the observed points on its faces:
        # within half a cell (3.75 mm) of the block's faces, plus pybullet's collision margin.
        np.testing.assert_allclose(lo, CENTRE - HALF, atol=0.00375 + 0.002)
        np.testing.assert_allclose(hi, CENTRE + HALF, atol=0.00375 + 0.002)
        mass, volume = twin.p.getDynamicsInfo(bodies[0], -1)[0], np.prod(2 * HALF)
        assert 0.7 * 500 * volume < mass < 1.6 * 500 * volume
    with World() as empty:
        assert twin_scene(empty, lambda c, q: np.zeros(len(q)), cloud) == []


def test_bad_input_is_refused(block_scene):
    cloud = block_scene.cloud
    with World() as w:
        with pytest.raises(ValueError, match="voxel"):
            twin_scene(w, _block_occupancy, cloud, voxel=0.5)
        with pytest.raises(ValueError, match="points"):
            twin_scene(w, _block_occupancy, cloud[:, :2])
