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
