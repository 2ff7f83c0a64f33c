"""A physics world that owns its own pybullet client.

The simulation's world frame coincides with the workspace frame F_S (origin at a corner of the
0.30 m workspace cube, table top at z = 0.05): every pose handed to or read from a :class:`World`
is expressed in F_S. Nothing here touches pybullet's global default client, so any number of
worlds live side by side in one process (one per worker).
"""

from __future__ import annotations

import contextlib
import ctypes
import os
import sys
from collections.abc import Iterator, Sequence
from pathlib import Path

import numpy as np
import pybullet
from pybullet_utils.bullet_client import BulletClient

__all__ = ["World"]


def _flush_c_stdio() -> None:
    try:
        ctypes.CDLL(None).fflush(None)
    except (OSError, AttributeError, TypeError):
        pass


@contextlib.contextmanager
def _quiet_stdout() -> Iterator[None]:
    """Send file descriptor 1 to the null device meanwhile: pybullet's C code prints an
    ``argv[0]=`` line (and its build time) on every connection."""
    try:
        sys.stdout.flush()
    except (AttributeError, OSError, ValueError):
        pass
    saved = os.dup(1)
    null = os.open(os.devnull, os.O_WRONLY)
    try:
        os.dup2(null, 1)
        _flush_c_stdio()  # what pybullet printed on import and C's stdio still buffers
        yield
    finally:
        _flush_c_stdio()
        os.dup2(saved, 1)
        os.close(saved)
        os.close(null)


class World:
    """A pybullet physics client with a fixed time step.

    Args:
        gui: open pybullet's GUI instead of the headless DIRECT mode.
        dt: physics time step in seconds (240 Hz by default, as pybullet recommends).
        gravity: acceleration along z in m/s².
        solver_iterations: number of constraint-solver iterations per step.
    """

    def __init__(self, gui: bool = False, dt: float = 1.0 / 240.0, gravity: float = -9.81,
                 solver_iterations: int = 50) -> None:
        if not dt > 0:
            raise ValueError(f"time step must be positive, got {dt}")
        self.gui = gui
        self.dt = dt
        self.gravity = gravity
        self.solver_iterations = solver_iterations
        with _quiet_stdout():
            self.p = BulletClient(connection_mode=pybullet.GUI if gui else pybullet.DIRECT)
        self._configure()

    def _configure(self) -> None:
        self.p.setPhysicsEngineParameter(fixedTimeStep=self.dt,
                                         numSolverIterations=self.solver_iterations,
                                         deterministicOverlappingPairs=1)
        self.p.setGravity(0.0, 0.0, self.gravity)
        self.steps = 0

    @property
    def client_id(self) -> int:
        """The pybullet ``physicsClientId`` of this world."""
        return self.p._client

    def step(self, n: int = 1) -> None:
        """Advance the simulation by ``n`` time steps."""
        for _ in range(n):
            self.p.stepSimulation()
        self.steps += n

    def load_urdf(self, path: str | Path, position: Sequence[float] = (0.0, 0.0, 0.0),
                  orientation: Sequence[float] = (0.0, 0.0, 0.0, 1.0), *, scale: float = 1.0,
                  fixed: bool = False) -> int:
        """Load a URDF and return its body id; raises ``FileNotFoundError``/``RuntimeError``."""
        path = Path(path)
        if not path.is_file():
            raise FileNotFoundError(f"URDF not found: {path}")
        try:
            return self.p.loadURDF(str(path), list(position), list(orientation),
                                   useFixedBase=fixed, globalScaling=scale)
        except pybullet.error as err:
            raise RuntimeError(f"pybullet could not load {path}: {err}") from err

    def remove_body(self, body: int) -> None:
        self.p.removeBody(body)

    def body_pose(self, body: int) -> tuple[np.ndarray, np.ndarray]:
        """Position ``(3,)`` and scalar-last quaternion ``(4,)`` of a body's base frame."""
        pos, orn = self.p.getBasePositionAndOrientation(body)
        return np.asarray(pos), np.asarray(orn)

    def save_state(self) -> int:
        """Snapshot the whole simulation in memory; returns a state id for :meth:`restore_state`."""
        return self.p.saveState()

    def restore_state(self, state: int) -> None:
        self.p.restoreState(stateId=state)

    def remove_state(self, state: int) -> None:
        self.p.removeState(state)

    def reset(self) -> None:
        """Remove every body and restore the world's settings."""
        self.p.resetSimulation()
        self._configure()

    def close(self) -> None:
        if getattr(self, "p", None) is not None:
            try:
                self.p.disconnect()
            except pybullet.error:
                pass
            self.p = None

    def __enter__(self) -> World:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def __del__(self) -> None:
        self.close()
