"""The main job on the embedded default: a packed scene, its observation, grasps and a picture.

:func:`run_demo` builds a packed scene from the object set (the embedded pybullet objects on a
fresh machine), renders a noisy depth image from a sampled viewpoint, turns it into the point
cloud, plans grasps on it, executes them in the simulator and writes ``scene.png``: the camera's
colour image, the point cloud with the grasps drawn as grippers coloured by outcome, and the
depth image. A planner callable ``(points, rng) -> grasps (K, 7)`` may be given (the trained
model's MAP planner in the full pipeline); the default is the top-down heuristic.

:func:`write_view` writes what a depth camera gives (the depth image, its intrinsics, the camera
pose) in the files ``sbi-grasp plan --depth`` reads, and the cloud the package makes of them.
"""

from __future__ import annotations

import os
import socket
import sys
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

__all__ = ["run_demo", "scene_figure", "draw_grasps", "write_view", "check_display",
           "DisplayError"]


class DisplayError(RuntimeError):
    """No X display to open pybullet's GUI on."""


def check_display(timeout: float = 2.0) -> None:
    """Raise :class:`DisplayError` unless the X server of ``$DISPLAY`` accepts a connection.

    pybullet's GUI waits forever for a display it cannot reach; this fails within ``timeout``
    seconds instead. Does nothing on macOS and Windows, whose GUIs need no X server.
    """
    if not sys.platform.startswith("linux"):
        return
    display = os.environ.get("DISPLAY", "")
    hint = "run without --gui (the picture needs no display), or under xvfb-run"
    if not display:
        raise DisplayError(f"--gui needs a display, but $DISPLAY is not set; {hint}")
    host, _, rest = display.rpartition(":")
    number = rest.split(".")[0]
    if not number.isdigit():
        raise DisplayError(f"cannot read the display number of $DISPLAY={display!r}; {hint}")
    try:
        if host in ("", "unix") or host.startswith("/"):
            _connect_unix(number, timeout)
        else:
            socket.create_connection((host, 6000 + int(number)), timeout=timeout).close()
    except OSError as err:
        raise DisplayError(f"no X server answers at $DISPLAY={display!r} ({err}); {hint}") from err


def _connect_unix(number: str, timeout: float) -> None:
    path = f"/tmp/.X11-unix/X{number}"
    last: OSError | None = None
    for address in ("\0" + path, path):  # the abstract socket first, then the file
        sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        sock.settimeout(timeout)
        try:
            sock.connect(address)
            return
        except OSError as err:
            last = err
        finally:
            sock.close()
    raise last


def write_view(folder: str | Path, depth: np.ndarray, K: np.ndarray, T_world_cam: np.ndarray,
              points: np.ndarray | None = None) -> Path:
    """Write one camera view in the files ``sbi-grasp plan --depth`` reads.

    Files: ``depth.npy`` (metres, float32, 0 = no reading), ``depth.png`` (16-bit, millimetres),
    ``intrinsics.txt`` (``fx,fy,cx,cy``), ``camera_pose.txt`` (``x,y,z,qx,qy,qz,qw``, the camera
    in the workspace frame, OpenCV axes) and, when given, ``cloud.npy`` (the ``(2048, 3)`` cloud
    in the workspace frame). Each is written under a temporary name and renamed.

    Args:
        folder: the folder (created).
        depth: ``(H, W)`` depth in metres.
        K: ``(3, 3)`` intrinsic matrix.
        T_world_cam: ``(4, 4)`` camera pose in F_S.
        points: the cloud made of the view.

    Returns:
        The folder.
    """
    from PIL import Image

    from sbi_grasp.geometry import matrix_to_quat

    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    depth = np.asarray(depth, dtype=np.float64)
    valid = np.isfinite(depth) & (depth > 0)
    metres = np.where(valid, depth, 0.0).astype(np.float32)
    millimetres = np.clip(np.round(metres * 1000.0), 0, 65535).astype(np.uint16)
    q = matrix_to_quat(np.asarray(T_world_cam, dtype=np.float64)[:3, :3])
    pose = [*np.asarray(T_world_cam, dtype=np.float64)[:3, 3], *q]

    def put(name: str, write: Callable[[Path], None]) -> None:
        tmp = folder / f".{name}.tmp{Path(name).suffix}"
        write(tmp)
        tmp.replace(folder / name)

    put("depth.npy", lambda f: np.save(f, metres))
    put("depth.png", lambda f: Image.fromarray(millimetres).save(f, format="PNG"))
    put("intrinsics.txt", lambda f: f.write_text(
        ",".join(f"{v:.6g}" for v in (K[0][0], K[1][1], K[0][2], K[1][2])) + "\n"))
    put("camera_pose.txt", lambda f: f.write_text(",".join(f"{v:.9g}" for v in pose) + "\n"))
    if points is not None:
        put("cloud.npy", lambda f: np.save(f, np.asarray(points, dtype=np.float32)))
    return folder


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


def scene_figure(rgb: np.ndarray, points: np.ndarray, depth: np.ndarray, grasps: np.ndarray,
                 success: np.ndarray, planner_name: str, n_objects: int,
                 samples: np.ndarray | None = None, passed: np.ndarray | None = None,
                 refused: np.ndarray | None = None):
    """The demo's picture: camera image, cloud with grasps as grippers, noisy depth image.

    Args:
        rgb: ``(H, W, 3)`` colour image.
        points: ``(N, 3)`` cloud in F_S, metres.
        depth: ``(H, W)`` depth image in metres (0 = no reading).
        grasps: ``(K, 7)`` executed grasps; ``success: (K,)`` their outcomes.
        planner_name: shown in the middle panel's title.
        n_objects: objects in the scene.
        samples: optional ``(M, 7)`` posterior samples (positions shown, 8 as grippers).
        passed, refused: optional ``(P, 7)`` candidates the planner's checks passed and
            ``(R, 7)`` those they refused, not executed (thin blue and thin grey grippers).

    Returns:
        The matplotlib figure (the caller saves and closes it).
    """
    import matplotlib.pyplot as plt
    from matplotlib.lines import Line2D

    fig = plt.figure(figsize=(15, 5.6))
    fig.subplots_adjust(left=0.01, right=0.95, bottom=0.04, top=0.86, wspace=0.08)
    ax0 = fig.add_subplot(1, 3, 1)
    ax0.imshow(rgb)
    ax0.set_title(f"camera image: {n_objects} objects")
    ax0.axis("off")

    ax1 = fig.add_subplot(1, 3, 2, projection="3d")
    ax1.scatter(points[:, 0], points[:, 1], points[:, 2], s=1, c=points[:, 2], cmap="viridis")
    handles = [Line2D([], [], color="tab:green", linewidth=2.5, label="grasp executed: lifted"),
               Line2D([], [], color="tab:red", linewidth=2.5, label="grasp executed: failed"),
               Line2D([], [], color="tab:olive", marker=".", linestyle="none", markersize=6,
                      label="observed cloud (coloured by height)")]
    for extra, color, what in ((refused, "0.6", "refused by the checks"),
                               (passed, "tab:blue", "passed the checks")):
        if extra is not None and len(extra):
            draw_grasps(ax1, extra, [color] * len(extra), linewidth=0.6)
            handles.append(Line2D([], [], color=color, linewidth=0.8,
                                  label=f"candidates {what} ({len(extra)})"))
    if samples is not None and len(samples):
        ax1.scatter(samples[:, 0], samples[:, 1], samples[:, 2], s=6, c="tab:orange")
        shown = min(8, len(samples))
        draw_grasps(ax1, samples[:shown], ["tab:orange"] * shown, linewidth=0.8)
        handles += [Line2D([], [], color="tab:orange", marker="o", linestyle="none",
                           markersize=3, label=f"posterior samples: positions ({len(samples)})"),
                    Line2D([], [], color="tab:orange", linewidth=0.8,
                           label=f"posterior samples: {shown} as grippers")]
    colors = ["tab:green" if s else "tab:red" for s in success]
    draw_grasps(ax1, grasps, colors, linewidth=2.5)
    ax1.set(xlim=(0, 0.3), ylim=(0, 0.3), zlim=(0, 0.3), xlabel="x [m]", ylabel="y [m]",
            zlabel="z [m]")
    ax1.legend(handles=handles, loc="upper left", fontsize=7, framealpha=0.8)
    ax1.set_title(f"point cloud and grasps\n{planner_name}", pad=14)

    ax2 = fig.add_subplot(1, 3, 3)
    im = ax2.imshow(np.where(depth > 0, depth, np.nan), cmap="magma")
    fig.colorbar(im, ax=ax2, label="depth [m]", fraction=0.046, pad=0.02)
    ax2.set_title("noisy depth image")
    ax2.axis("off")
    return fig


def run_demo(out: str | Path, *, seed: int = 0, objects: str | None = None, gui: bool = False,
             n_objects: int = 5, planner=None, posterior_samples: Callable | None = None,
             save_view: str | Path | None = None) -> str:
    """Run the demo and write ``scene.png`` under ``out``; returns a printable summary.

    Args:
        planner: a planner pipeline (:class:`inference.pipeline.GraspPlanner`, or anything
            with ``name`` and ``plan_cloud(points, rng)`` returning its result); its chosen
            grasp is executed, and its passed and refused candidates are drawn. ``None``: the
            top-down heuristic's first five grasps, each executed from the same settled scene.
        posterior_samples: optional ``points -> grasps (M, 7)`` drawn in the picture.
        save_view: a folder to write the camera view to (:func:`write_view`).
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
    if gui:
        check_display()
    rng = np.random.default_rng(seed)
    world = World(gui=gui)
    passed = refused = None
    declined = None
    name = "top-down heuristic" if planner is None else planner.name
    try:
        scene = build_scene(world, object_set(objects), rng, n_objects=n_objects)
        intr = CameraIntrinsics()
        T_world_cam = sample_viewpoint(rng)
        depth = render_depth(world, intr, T_world_cam)
        depth = DexNoise().apply(depth, np.random.default_rng(scene.latent.noise_seed))
        rgb = render_rgb(world, intr, T_world_cam)
        points = point_cloud(depth, intr.K, T_world_cam, rng=rng)
        if save_view is not None:
            write_view(save_view, depth, intr.K, T_world_cam, points)
        t0 = time.perf_counter()
        if planner is None:
            grasps = top_down_candidates(points)[:5]
        else:
            res = planner.plan_cloud(points, rng)
            others = np.ones(len(res.candidates), bool)
            if res.chosen is not None:
                others[res.chosen] = False
            passed = res.candidates[others & res.passed]
            refused = res.candidates[others & ~res.passed]
            grasps = res.candidates[[res.chosen]] if res.chosen is not None else np.zeros((0, 7))
            declined = res.declined
        plan_seconds = time.perf_counter() - t0
        samples = None if posterior_samples is None else np.asarray(posterior_samples(points))
        outcomes = GraspSimulator(world).execute(grasps, scene.object_ids,
                                                 **scene.grasp_dynamics())
    finally:
        world.close()

    fig = scene_figure(rgb, points, depth, grasps, outcomes.success, name,
                       scene.latent.n_objects, samples, passed=passed, refused=refused)
    path = out / "scene.png"
    tmp = path.with_name("scene.tmp.png")
    fig.savefig(tmp, dpi=110)
    plt.close(fig)
    tmp.replace(path)
    lines = [f"planner: {name} ({plan_seconds:.2f} s)"]
    if passed is not None:
        lines.append(f"candidates: {len(passed) + len(grasps)} passed the checks, "
                     f"{len(refused)} refused")
    if declined is not None:
        lines.append(f"no grasp: the planner declined the view ({declined})")
    lines += [f"grasp {i}: {REASONS[r]}" for i, r in enumerate(outcomes.reason)]
    if save_view is not None:
        lines.append(f"camera view written to {save_view} (plan it with `sbi-grasp plan "
                     f"--depth {Path(save_view) / 'depth.png'} --intrinsics "
                     f"$(cat {Path(save_view) / 'intrinsics.txt'}) --camera-pose "
                     f"$(cat {Path(save_view) / 'camera_pose.txt'})`)")
    rate = outcomes.success.mean() if len(grasps) else 0.0
    return "\n".join([*lines, f"{int(outcomes.success.sum())}/{len(grasps)} lifted "
                      f"({100 * rate:.0f} %); picture: {path}"])
