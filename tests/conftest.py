"""Shared fixtures: one smoke-preset SNRE run serves every test that needs a trained run; one
Panda arm world per test module that needs the arm."""

import pytest


@pytest.fixture(scope="session")
def smoke_run(tmp_path_factory):
    """Directory of a finished ``run_snre(rounds=2, preset="smoke")`` (6-DoF, embedded objects)."""
    from inference.snre import run_snre

    run_dir = tmp_path_factory.mktemp("smoke") / "run"
    run_snre(rounds=2, preset="smoke", run_dir=run_dir, progress=False)
    return run_dir


@pytest.fixture(scope="module")
def panda():
    """The Panda arm's collision world (``ArmWorld(panda_arm())``), one per test module: tests
    that add boxes clear them again."""
    from sbi_grasp.reach.arm import ArmWorld, panda_arm

    with ArmWorld(panda_arm()) as aw:
        yield aw


@pytest.fixture(scope="module")
def block_scene():
    """A 4 × 4 × 6 cm block (narrower than the 8 cm opening) standing at the workspace's centre
    on a table, and the cloud of one noiseless view of it: ``SimpleNamespace(world, block,
    cloud, half, centre)``. Tests that move the block put it back."""
    from types import SimpleNamespace

    import numpy as np
    import pybullet

    from sbi_grasp.geometry import TABLE_HEIGHT
    from sbi_grasp.perception import point_cloud
    from sbi_grasp.sim.camera import CameraIntrinsics, look_at, render_depth
    from sbi_grasp.sim.world import World

    def box(half, position, mass=0.0):
        col = world.p.createCollisionShape(pybullet.GEOM_BOX, halfExtents=list(half))
        vis = world.p.createVisualShape(pybullet.GEOM_BOX, halfExtents=list(half))
        return world.p.createMultiBody(mass, col, vis, basePosition=list(position))

    half = np.array([0.02, 0.02, 0.03])
    centre = np.array([0.15, 0.15, TABLE_HEIGHT + half[2]])
    world = World()
    box((0.5, 0.5, 0.025), (0.15, 0.15, TABLE_HEIGHT - 0.025))
    block = box(half, centre, mass=0.1)
    world.p.changeDynamics(block, -1, lateralFriction=1.0)
    intr = CameraIntrinsics()
    T = look_at((0.35, 0.0, 0.6), (0.15, 0.15, 0.05))
    cloud = point_cloud(render_depth(world, intr, T), intr.K, T, np.random.default_rng(0))
    yield SimpleNamespace(world=world, block=block, cloud=cloud, half=half, centre=centre)
    world.close()


@pytest.fixture(scope="module")
def hidden_scene():
    """A 4 cm cube behind a wall, out of the camera's view, and the cloud of that view:
    ``SimpleNamespace(world, bodies (cube, wall), cloud, meshes (the true shapes), hidden (the
    cube's centre))``."""
    from types import SimpleNamespace

    import numpy as np
    import pybullet
    import trimesh

    from sbi_grasp.geometry import TABLE_HEIGHT
    from sbi_grasp.perception import point_cloud
    from sbi_grasp.sim.camera import CameraIntrinsics, look_at, render_depth
    from sbi_grasp.sim.world import World

    def box(half, position, mass=0.0):
        col = world.p.createCollisionShape(pybullet.GEOM_BOX, halfExtents=list(half))
        return world.p.createMultiBody(mass, col, basePosition=list(position))

    hidden = (0.12, 0.15, TABLE_HEIGHT + 0.02)
    wall = ((0.005, 0.06, 0.06), (0.20, 0.15, TABLE_HEIGHT + 0.06))
    world = World()
    box((0.5, 0.5, 0.025), (0.15, 0.15, TABLE_HEIGHT - 0.025))
    bodies = (box((0.02, 0.02, 0.02), hidden, mass=0.1), box(*wall))
    intr = CameraIntrinsics()
    T = look_at((0.45, 0.15, 0.13), (0.10, 0.15, 0.08))
    cloud = point_cloud(render_depth(world, intr, T), intr.K, T, np.random.default_rng(0))
    meshes = [trimesh.creation.box(extents=[0.04] * 3,
                                   transform=trimesh.transformations.translation_matrix(hidden)),
              trimesh.creation.box(extents=2 * np.asarray(wall[0]),
                                   transform=trimesh.transformations.translation_matrix(wall[1]))]
    yield SimpleNamespace(world=world, bodies=bodies, cloud=cloud, meshes=meshes, hidden=hidden)
    world.close()


@pytest.fixture(scope="session")
def packed_view():
    """One noisy view of a packed scene of the embedded objects (the protocol's rendering, seed
    7 round 0): the cloud ``(2048, 3)`` a planner reads."""
    from sbi_grasp.evaluation.protocol import ClutterConfig, RoundStreams, observe_round_view

    return observe_round_view(ClutterConfig(objects="pybullet_random"), RoundStreams(7, 0))
