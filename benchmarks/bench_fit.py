"""Which objects the hand can close across at all, standing as packed scenes place them.

A parallel-jaw grasp of an upright object closes across a horizontal section of it. This script
measures, for each object of a folder, the narrowest width of such sections: the smallest
caliper width (over all closing directions) of the object's horizontal slabs ``--slab`` high,
the narrowest slab over its height, and the same for its top slab (where top-down grasps hold).
At a placement scale ``s`` an object fits when ``s`` times that width leaves ``--clearance`` on
each side of the open hand (the Panda hand's inner gap, 7.77 cm); the fraction of the set's
scale range (VGN's packed U(0.7, 0.9)) for which it fits is the share of its placements any
grasp across it can take. The widths are those of each slab's convex hull, so a concave object
(a mug's handle) may fit better than listed.

    python benchmarks/bench_fit.py /work/shared/assets/vgn/packed/test [--clearance 0.002]
    python benchmarks/bench_fit.py /work/shared/assets/vgn/pile/train --heldout

``--runs RUN.json...`` (``evaluate`` summaries made on that folder's objects) rebuilds each
round's scene, looks up the scale of the object each attempt was aimed at, and splits the
attempts (and how many of them lifted) by whether that placement fits; an object placed twice
in a round at scales on both sides of the limit counts as unknown. ``--replay`` replays every
attempt (the round's scene rebuilt, the grasps before it executed as recorded; a run's grasps
replay exactly), renders its view again and splits the attempts also by the verdict of the
width check (a preset's ``width_check``, :class:`inference.pipeline.WidthCheck`) on
that view: how many too-wide placements it catches, and how many fitting ones it would skip.

    python benchmarks/bench_fit.py /work/shared/assets/vgn/packed/test --replay \
        --runs runs/ev/pt_vt_s0.json
"""

from __future__ import annotations

import argparse

import numpy as np

from sbi_grasp.perception import caliper_width
from sbi_grasp.sim.hand import PANDA_INNER_GAP


def slab_points(mesh, z0: float, z1: float) -> np.ndarray:
    """Points whose convex hull is that of the mesh's part between heights ``z0`` and ``z1``:
    its vertices in the slab and its edges' crossings of the two planes."""
    v = mesh.vertices
    a, b = v[mesh.edges_unique[:, 0]], v[mesh.edges_unique[:, 1]]
    out = [v[(v[:, 2] >= z0) & (v[:, 2] <= z1)]]
    for z in (z0, z1):
        cross = (a[:, 2] - z) * (b[:, 2] - z) < 0
        t = (z - a[cross, 2]) / (b[cross, 2] - a[cross, 2])
        out.append(a[cross] + t[:, None] * (b[cross] - a[cross]))
    return np.concatenate(out)


def slab_widths(mesh, slab: float, step: float = 0.005) -> tuple[float, float]:
    """(narrowest slab's width, top slab's width) of an upright mesh."""
    lo, hi = mesh.bounds[:, 2]
    widths = []
    for z0 in np.arange(lo, max(lo, hi - slab) + 1e-9, step):
        xy = slab_points(mesh, z0, min(z0 + slab, hi))[:, :2]
        if len(np.unique(np.round(xy, 6), axis=0)) >= 3:
            widths.append(caliper_width(xy))
    xy = slab_points(mesh, hi - slab, hi)[:, :2]
    return min(widths), caliper_width(xy)


def fit_share(width: float, limit: float, low: float, high: float) -> float:
    """Share of scales U(low, high) at which ``scale * width <= limit``."""
    return float(np.clip((limit / width - low) / (high - low), 0.0, 1.0))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("folder", help="a folder of URDFs in VGN's layout")
    ap.add_argument("--heldout", action="store_true",
                    help="only the committed held-out objects (of VGN's pile/train)")
    ap.add_argument("--opening", type=float, default=PANDA_INNER_GAP,
                    help="inner gap of the open hand (m)")
    ap.add_argument("--clearance", type=float, default=0.002, help="room left on each side (m)")
    ap.add_argument("--slab", type=float, default=0.02, help="height of a section (m)")
    ap.add_argument("--scale", nargs=2, type=float, default=None, metavar=("LOW", "HIGH"),
                    help="placement scale range (default: the set's, VGN's packed U(0.7, 0.9); "
                         "its piles use U(0.8, 1.0))")
    ap.add_argument("--runs", nargs="*", default=(), help="evaluate summaries to split")
    ap.add_argument("--replay", action="store_true",
                    help="replay the runs' attempts and split them by the width check's verdict "
                         "too (a preset's width_check)")
    args = ap.parse_args()
    from sbi_grasp.sim.assets import UrdfFolder
    from sbi_grasp.sim.splits import heldout_names

    objects = UrdfFolder(args.folder, only=heldout_names() if args.heldout else None)
    low, high = objects.scale_range if args.scale is None else args.scale
    limit = args.opening - 2 * args.clearance
    print(f"{args.folder}: scale U({low}, {high}); fits when the section is at most "
          f"{100 * limit:.2f} cm wide ({100 * args.opening:.2f} cm opening, "
          f"{1000 * args.clearance:.0f} mm each side)")
    print(f"{'object':40s} {'narrowest cm':>12s} {'top cm':>7s} {'fits: any':>9s} {'top':>5s}")
    shares, narrowest = [], {}
    for spec in objects.objects:
        narrow, top = slab_widths(spec.load_collision_mesh(), args.slab)
        any_fit, top_fit = fit_share(narrow, limit, low, high), fit_share(top, limit, low, high)
        shares.append(any_fit)
        narrowest[spec.name] = narrow
        print(f"{spec.name:40s} {100 * narrow:12.2f} {100 * top:7.2f} {100 * any_fit:8.0f}% "
              f"{100 * top_fit:4.0f}%")
    print(f"objects that fit in every placement: {sum(s == 1 for s in shares)} of {len(shares)}; "
          f"mean share of placements that fit: {100 * np.mean(shares):.1f} %")
    if args.runs:
        split_runs(args.runs, objects, narrowest, limit, replay=args.replay)


def split_runs(paths, objects, narrowest, limit, replay: bool = False) -> None:
    """Attempts of the runs at ``paths`` by whether the placement aimed at fits the hand; with
    ``replay``, each attempt is replayed (the round's scene, every earlier grasp executed as
    recorded), its view rendered again and the width check's verdict taken on it."""
    import json
    from collections import Counter

    from sbi_grasp.collision import MAX_CLOSING_TILT
    from sbi_grasp.evaluation.protocol import ClutterConfig, RoundStreams, _build, replay_run
    from sbi_grasp.geometry import quat_to_matrix
    from sbi_grasp.perception import top_width
    from sbi_grasp.sim.world import World

    tally = Counter()
    tilt = np.sin(np.radians(MAX_CLOSING_TILT))

    def kind_of(scene, body) -> str:
        return ("unknown" if body is None else "fits" if scene.specs[body].scale
                * narrowest[scene.specs[body].name] <= limit else "too wide")

    for path in paths:
        summary = json.loads(open(path).read())
        if replay:
            for rep in replay_run(summary, objects):
                a, g = rep.attempt, np.asarray(rep.attempt["grasp"], float)
                across = abs(quat_to_matrix(g[3:])[2, 1]) <= tilt
                flagged = bool(across and top_width(rep.points, g[:3]) > limit)
                kind = kind_of(rep.scene, rep.scene.nearest_object(g[:3]))
                tally[rep.row, kind, flagged, a["outcome"] == "success"] += 1
            continue
        config = ClutterConfig.from_dict(summary["config"])
        with World() as world:
            for row, result in summary["results"].items():
                for seed in result["seeds"]:
                    for rnd in seed["rounds"]:
                        scene = _build(world, objects, RoundStreams(seed["seed"], rnd["round"])
                                       .scene(), config)
                        fits = {}
                        for b in scene.object_ids:
                            fits.setdefault(scene.specs[b].name, set()).add(kind_of(scene, b))
                        for a in rnd["attempts"]:
                            if a.get("grasp") is None:
                                continue
                            seen = fits.get(a.get("aimed"), {"unknown"})
                            kind = "unknown" if len(seen) != 1 else next(iter(seen))
                            tally[row, kind, None, a["outcome"] == "success"] += 1
    for row in sorted({k[0] for k in tally}):
        print(f"{row}: attempts aimed at a placement that ...")
        for kind in ("fits", "too wide", "unknown"):
            for flag in (None, False, True):
                ok, n = tally[row, kind, flag, True], (tally[row, kind, flag, True]
                                                       + tally[row, kind, flag, False])
                if n or (flag is not None and replay and kind != "unknown"):
                    what = {None: "", False: ", passed by the width check",
                            True: ", flagged by the width check"}[flag]
                    rate = f"({100 * ok / n:5.1f} %)" if n else ""
                    print(f"  {kind:9s}{what:28s} {ok:5d} / {n:5d} lifted {rate}")


if __name__ == "__main__":
    main()
