"""Shared fixtures: one smoke-preset SNRE run serves every test that needs a trained run."""

import pytest


@pytest.fixture(scope="session")
def smoke_run(tmp_path_factory):
    """Directory of a finished ``run_snre(rounds=2, preset="smoke")`` (6-DoF, embedded objects)."""
    from inference.snre import run_snre

    run_dir = tmp_path_factory.mktemp("smoke") / "run"
    run_snre(rounds=2, preset="smoke", run_dir=run_dir, progress=False)
    return run_dir
