"""The main job on the embedded default: a packed scene, its observation, grasps and a picture.

:func:`run_demo` builds a packed scene from the object set (the embedded pybullet objects on a
fresh machine), renders a noisy depth image from a sampled viewpoint, turns it into the point
cloud, plans grasps on it, executes them in the simulator and writes ``scene.png``: the camera's
colour image, the point cloud with the grasps drawn as grippers coloured by outcome, and the
depth image. A planner callable ``(points, rng) -> grasps (K, 7)`` may be given (the trained
model's MAP planner in the full pipeline); the default is the top-down heuristic.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

__all__ = ["run_demo", "draw_grasps"]


def _gripper_lines(h: np.ndarray, opening: float = 0.08, depth: float = 0.05) -> np.ndarray:
    """Line segments ``(5, 2, 3)`` of a schematic parallel-jaw gripper at grasp ``h (7,)``."""
    from sbi_grasp.geometry import quat_to_matrix

    R = quat_to_matrix(h[3:])
    x = h[:3]
    y_axis, z_axis = R[:, 1], R[:, 2]
    half = opening / 2
    tip_l, tip_r = x + half * y_axis + depth / 2 * z_axis, x - half * y_axis + depth / 2 * z_axis
    base_l, base_r = tip_l - depth * z_axis, tip_r - depth * z_axis
    palm = (base_l + base_r) / 2
    wrist = palm - 0.04 * z_axis
    return np.array([[tip_l, base_l], [tip_r, base_r], [base_l, base_r], [palm, wrist],
                     [wrist, wrist]])


def draw_grasps(ax, grasps: np.ndarray, colors, linewidth: float = 2.0) -> None:
    """Draw grasps ``(K, 7)`` as grippers on a 3-D matplotlib axis."""
    for h, c in zip(grasps, colors, strict=True):
        for seg in _gripper_lines(np.asarray(h, float)):
            ax.plot(seg[:, 0], seg[:, 1], seg[:, 2], color=c, linewidth=linewidth)


def run_demo(out: str | Path, *, seed: int = 0, objects: str | None = None, gui: bool = False,
             n_objects: int = 5, planner: Callable | None = None, max_grasps: int = 5,
             planner_name: str = "top-down heuristic",
             posterior_samples: Callable | None = None) -> str:
    """Run the demo and write ``scene.png`` under ``out``; returns a printable summary.

    Args:
        planner: ``(points, rng) -> grasps (K, 7)`` ranked best first; the first
            ``max_grasps`` are executed, each from the same settled scene.
        posterior_samples: optional ``points -> grasps (M, 7)`` drawn in the picture.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from sbi_grasp.heuristic import top_down_candidates
    from sbi_grasp.perception import point_cloud
    from sbi_grasp.sim.assets import object_set
    from sbi_grasp.sim.camera import (
        CameraIntrinsics,
        DexNoise,
        render_depth,
        render_rgb,
        sample_viewpoint,
    )
    from sbi_grasp.sim.gripper import REASONS, GraspSimulator
    from sbi_grasp.sim.scene import build_scene
    from sbi_grasp.sim.world import World

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(seed)
    world = World(gui=gui)
    try:
        scene = build_scene(world, object_set(objects), rng, n_objects=n_objects)
        intr = CameraIntrinsics()
        T_world_cam = sample_viewpoint(rng)
        depth = render_depth(world, intr, T_world_cam)
        depth = DexNoise().apply(depth, np.random.default_rng(scene.latent.noise_seed))
        rgb = render_rgb(world, intr, T_world_cam)
        points = point_cloud(depth, intr.K, T_world_cam, rng=rng)
        t0 = time.perf_counter()
        if planner is None:
            grasps = top_down_candidates(points)[:max_grasps]
        else:
            grasps = np.asarray(planner(points, rng))[:max_grasps]
        plan_seconds = time.perf_counter() - t0
        samples = None if posterior_samples is None else np.asarray(posterior_samples(points))
        outcomes = GraspSimulator(world).execute(grasps, scene.object_ids,
                                                 **scene.grasp_dynamics())
    finally:
        world.close()

    fig = plt.figure(figsize=(15, 5))
    ax0 = fig.add_subplot(1, 3, 1)
    ax0.imshow(rgb)
    ax0.set_title(f"scene: {scene.latent.n_objects} objects")
    ax0.axis("off")
    ax1 = fig.add_subplot(1, 3, 2, projection="3d")
    ax1.scatter(points[:, 0], points[:, 1], points[:, 2], s=1, c=points[:, 2], cmap="viridis")
    if samples is not None and len(samples):
        ax1.scatter(samples[:, 0], samples[:, 1], samples[:, 2], s=6, c="tab:orange",
                    label="posterior samples (x)")
        draw_grasps(ax1, samples[:8], ["tab:orange"] * min(8, len(samples)), linewidth=0.8)
        ax1.legend(loc="upper left", fontsize=7)
    colors = ["tab:green" if s else "tab:red" for s in outcomes.success]
    draw_grasps(ax1, grasps, colors, linewidth=2.5)
    ax1.set(xlim=(0, 0.3), ylim=(0, 0.3), zlim=(0, 0.3), xlabel="x", ylabel="y", zlabel="z")
    ax1.set_title(f"point cloud and {planner_name} grasps\n(green: lifted, red: failed)")
    ax2 = fig.add_subplot(1, 3, 3)
    im = ax2.imshow(np.where(depth > 0, depth, np.nan), cmap="magma")
    fig.colorbar(im, ax=ax2, label="depth [m]")
    ax2.set_title("noisy depth image")
    ax2.axis("off")
    fig.tight_layout()
    path = out / "scene.png"
    tmp = path.with_name("scene.tmp.png")
    fig.savefig(tmp, dpi=110)
    plt.close(fig)
    tmp.replace(path)
    lines = [f"planner: {planner_name} ({plan_seconds:.2f} s)"]
    lines += [f"grasp {i}: {REASONS[r]}" for i, r in enumerate(outcomes.reason)]
    rate = outcomes.success.mean() if len(grasps) else 0.0
    return "\n".join([*lines, f"{int(outcomes.success.sum())}/{len(grasps)} lifted "
                      f"({100 * rate:.0f} %); picture: {path}"])
