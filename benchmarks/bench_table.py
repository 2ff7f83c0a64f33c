"""Table removal under Dex depth noise: a fixed-height cut against the depth-scale correction.

Packed scenes of the evaluation objects ($SBI_GRASP_OBJECTS test split, else the embedded set),
one Dex-noise view each. For every view the same pixels are back-projected twice, from the noisy
depth and from the true depth, so each cloud point knows whether it truly lies on the table.
Reports the fraction of table points in the segmented clouds (median, 90th percentile, max), the
fraction of object points kept, and the error of the estimated depth scale.

    python benchmarks/bench_table.py [--scenes 40]
"""

from __future__ import annotations

import argparse
import warnings

import numpy as np

warnings.simplefilter("ignore")


def main() -> None:
    from sbi_grasp.geometry import Workspace
    from sbi_grasp.perception import depth_to_points, table_depth_scale
    from sbi_grasp.sim.assets import object_set
    from sbi_grasp.sim.camera import CameraIntrinsics, DexNoise, render_depth, sample_viewpoint
    from sbi_grasp.sim.scene import build_scene
    from sbi_grasp.sim.world import World

    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--scenes", type=int, default=40)
    args = ap.parse_args()
    ws, h = Workspace(), Workspace().table_height
    objects = object_set(None, "test")
    intr = CameraIntrinsics()
    noise = DexNoise(gp_prob=1.0)  # the additive field in every view: the harder case
    rows = {"fixed cut, 5 mm (before)": [], "scale corrected, 1 cm (now)": []}
    scale_err = []
    with World() as world:
        for i in range(args.scenes):
            rng = np.random.default_rng(20_000 + i)
            world.reset()
            build_scene(world, objects, rng, n_objects=5)
            T = sample_viewpoint(rng)
            d0 = render_depth(world, intr, T)
            d = noise.apply(d0, rng)
            valid = (d0 > 0) & (d > 0)
            alpha = float(np.median(d[valid] / d0[valid]))
            p = depth_to_points(np.where(valid, d, 0), intr.K, T)
            truth = depth_to_points(np.where(valid, d0, 0), intr.K, T)
            c = T[:3, 3]
            est = table_depth_scale(p, c, ws)
            scale_err.append(abs(est - alpha) if est is not None else np.inf)
            corrected = c + (p - c) / est if est is not None else p
            on_table = truth[:, 2] <= h + 0.002
            objects_seen = (ws.contains(truth) & ~on_table).sum()
            for name, pts, margin in (("fixed cut, 5 mm (before)", p, 0.005),
                                      ("scale corrected, 1 cm (now)", corrected, 0.01)):
                keep = ws.contains(pts) & (pts[:, 2] > h + margin)
                rows[name].append((on_table[keep].mean() if keep.any() else 0.0,
                                   (keep & ~on_table).sum() / max(1, objects_seen)))
    print(f"{args.scenes} views; depth scale error: median {np.median(scale_err):.1e}, "
          f"max {np.max(scale_err):.1e}")
    print(f"{'segmentation':<30} {'table share median':>18} {'p90':>6} {'max':>6} "
          f"{'object pts kept':>16}")
    for name, v in rows.items():
        v = np.array(v)
        print(f"{name:<30} {np.median(v[:, 0]):18.3f} {np.quantile(v[:, 0], 0.9):6.3f} "
              f"{v[:, 0].max():6.3f} {v[:, 1].mean():16.3f}")


if __name__ == "__main__":
    main()
