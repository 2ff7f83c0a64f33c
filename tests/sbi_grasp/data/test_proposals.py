"""The built-in proposals: one meaning of "uniform" (above the table), unit orientations."""

import numpy as np
import pytest

from sbi_grasp.data.proposals import (
    Proposal,
    TopDownProposal,
    UniformProposal,
    proposal_from_name,
    uniform_positions,
)
from sbi_grasp.geometry import TABLE_HEIGHT, WORKSPACE_SIZE, Workspace, quat_to_matrix

POINTS = np.zeros((2048, 3))


@pytest.mark.parametrize("name", ["uniform", "topdown"])
def test_grasps_lie_above_the_table_with_unit_quaternions(name):
    proposal = proposal_from_name(name)
    assert isinstance(proposal, Proposal) and proposal.name == name
    h = proposal.sample(POINTS, 4000, np.random.default_rng(0))
    assert h.shape == (4000, 7)
    x = h[:, :3]
    assert x[:, 2].min() >= TABLE_HEIGHT and x.max() <= WORKSPACE_SIZE and x.min() >= 0
    # Uniform over the box above the table: each coordinate's mean is its box centre (4000
    # draws: standard error 0.087 / sqrt(4000) = 1.4 mm for x, y; 5 standard errors allowed).
    centre = [WORKSPACE_SIZE / 2, WORKSPACE_SIZE / 2, (TABLE_HEIGHT + WORKSPACE_SIZE) / 2]
    np.testing.assert_allclose(x.mean(0), centre, atol=0.007)
    np.testing.assert_allclose(np.linalg.norm(h[:, 3:], axis=-1), 1, atol=1e-12)
    approach = quat_to_matrix(h[:, 3:])[:, :, 2]
    if name == "topdown":
        np.testing.assert_allclose(approach, np.tile([0, 0, -1.0], (4000, 1)), atol=1e-12)
    else:  # uniform on S³: the approach axis is uniform on S², mean 0 (sd 1/sqrt(3) each)
        assert np.abs(approach.mean(0)).max() < 5 * 0.577 / np.sqrt(4000)


def test_uniform_positions_follow_the_workspace():
    ws = Workspace(size=0.2, table_height=0.1)
    x = uniform_positions(500, np.random.default_rng(1), ws)
    assert x[:, 2].min() >= 0.1 and x.max() <= 0.2
    h = UniformProposal(ws).sample(POINTS, 500, np.random.default_rng(1))
    np.testing.assert_array_equal(h[:, :3], x)  # positions are drawn first
    assert TopDownProposal(ws).sample(POINTS, 500, np.random.default_rng(1))[:, 2].min() >= 0.1
    with pytest.raises(ValueError, match="unknown proposal"):
        proposal_from_name("cube")
