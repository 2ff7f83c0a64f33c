"""The ``sbi-grasp`` command line. Commands import what they need lazily, inside themselves."""

from __future__ import annotations

from pathlib import Path

import click

__all__ = ["main"]


@click.group(context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(package_name="sbi-grasp")
@click.option("--threads", type=click.IntRange(min=1), default=1, show_default=True,
              envvar="SBI_GRASP_THREADS",
              help="torch threads of this process: the MAP's prior draws and ranking use "
                   "them (its refinement steps always run on one), as do HMC and training; "
                   "more threads than free cores oversubscribe a busy machine")
def main(threads: int) -> None:
    """Grasp planning by simulation-based Bayesian inference."""
    import torch

    torch.set_num_threads(threads)


@main.command()
@click.option("--scenes", type=click.IntRange(min=1), default=8, show_default=True)
@click.option("--grasps-per-scene", type=click.IntRange(min=1), default=100, show_default=True)
@click.option("--proposal", type=click.Choice(["uniform", "topdown"]), default="uniform",
              show_default=True, help="where the grasps come from")
@click.option("--out", type=click.Path(file_okay=False, path_type=Path), required=True)
@click.option("--workers", type=click.IntRange(min=1), default=1, show_default=True,
              help="local processes (each keeps its own pybullet world)")
@click.option("--ray-address", default=None,
              help="run on a Ray cluster at this address ('auto', 'local', or host:port)")
@click.option("--seed", type=int, default=0, show_default=True, help="root seed")
@click.option("--objects", default=None,
              help="folder of object URDFs (default: $SBI_GRASP_OBJECTS, else the embedded set)")
@click.option("--split", type=click.Choice(["train", "test"]), default="train", show_default=True)
@click.option("--n-objects", type=click.IntRange(min=1), default=None,
              help="fixed object count (default N ~ Pois(4) + 1)")
@click.option("--scenes-per-shard", type=click.IntRange(min=1), default=4, show_default=True)
@click.option("--depth-noise", type=click.Choice(["dex", "none"]), default="dex",
              show_default=True)
@click.option("--occupancy-uniform", type=click.IntRange(min=0), default=2048, show_default=True,
              help="uniform occupancy queries per scene")
@click.option("--occupancy-surface", type=click.IntRange(min=0), default=2048, show_default=True,
              help="near-surface occupancy queries per scene")
def simulate(scenes, grasps_per_scene, proposal, out, workers, ray_address, seed, objects, split,
             n_objects, scenes_per_shard, depth_noise, occupancy_uniform,
             occupancy_surface) -> None:
    """Simulate a grasp dataset (resumable: rerun the same command to finish a killed run)."""
    from sbi_grasp.data.executors import executor_from_options
    from sbi_grasp.data.generate import SimulationConfig
    from sbi_grasp.data.generate import simulate as run

    config = SimulationConfig(
        scenes=scenes, grasps_per_scene=grasps_per_scene, proposal=proposal, seed=seed,
        objects=objects, split=split, n_objects=n_objects, scenes_per_shard=scenes_per_shard,
        depth_noise=depth_noise, occupancy_uniform=occupancy_uniform,
        occupancy_surface=occupancy_surface)
    root = run(config, out, executor=executor_from_options(workers, ray_address))
    click.echo(f"dataset written to {root}")


@main.command()
@click.option("--out", type=click.Path(file_okay=False, path_type=Path), default=Path("out/demo"),
              show_default=True)
@click.option("--seed", type=int, default=0, show_default=True)
@click.option("--objects", default=None, help="folder of object URDFs (default: embedded set)")
@click.option("--gui", is_flag=True, help="open the pybullet GUI")
@click.option("--planner", type=click.Choice(["model", "heuristic"]), default="model",
              show_default=True,
              help="the MAP of the shipped 6-DoF model (approach prior), or the heuristic")
@click.option("--model-dir", type=click.Path(file_okay=False, path_type=Path), default=None,
              help="a run directory or model folder instead of the shipped model")
def demo(out, seed, objects, gui, planner, model_dir) -> None:
    """Sample a packed scene, plan with the trained model, execute, and draw it all."""
    from sbi_grasp.demo import run_demo

    if planner == "heuristic":
        click.echo(run_demo(out, seed=seed, objects=objects, gui=gui))
        return
    from inference.models_store import load_trained
    from inference.posterior import sites_to_grasps

    try:
        trained = load_trained(model_dir, model="packed_6dof_topdown")
    except FileNotFoundError as err:
        raise click.ClickException(f"{err}; or run `sbi-grasp demo --planner heuristic`") from err

    def plan(points, rng):
        res = trained.posterior(points).map(seed=int(rng.integers(2**31 - 1)), return_all=True)
        return res["grasps"].double().numpy()

    def samples(points):
        s = trained.posterior(points).sample(4, num_chains=32, warmup_steps=30, seed=seed)
        return sites_to_grasps(s["x"], s["q"]).double().numpy()

    click.echo(run_demo(out, seed=seed, objects=objects, gui=gui, planner=plan, max_grasps=1,
                        planner_name=f"MAP of the 6-DoF model {trained.model}",
                        posterior_samples=samples))


@main.command()
@click.option("--preset", type=click.Choice(["smoke", "default", "paper"]), default="default",
              show_default=True)
@click.option("--rounds", type=click.IntRange(min=0), default=2, show_default=True)
@click.option("--run-dir", type=click.Path(file_okay=False, path_type=Path), required=True,
              help="run directory (rerun the same command to resume)")
@click.option("--model", default="packed_6dof", show_default=True,
              help="model file in models/ (packed_6dof, topdown_4dof, or your fork)")
@click.option("--objects", default=None, help="folder of object URDFs")
@click.option("--seed", type=int, default=0, show_default=True)
@click.option("--workers", type=click.IntRange(min=1), default=None)
@click.option("--ray-address", default=None)
@click.option("--occupancy-from", type=click.Path(exists=True, dir_okay=False), default=None,
              help="reuse a trained occupancy network checkpoint instead of training one")
def train(preset, rounds, run_dir, model, objects, seed, workers, ray_address,
          occupancy_from) -> None:
    """Train the occupancy network and SNRE rounds (inference.run_snre)."""
    from inference.snre import run_snre

    overrides = {"model": model, "objects": objects, "seed": seed,
                 "occupancy_from": occupancy_from}
    if workers is not None:
        overrides["workers"] = workers
    if ray_address is not None:
        overrides["ray_address"] = ray_address
    result = run_snre(rounds=rounds, preset=preset, run_dir=run_dir, **overrides)
    for name, gsr in result.table_ii.items():
        click.echo(f"GSR of {name:>8}: {gsr:6.2f} %")
    click.echo(f"run written to {result.run_dir}")


@main.command()
@click.argument("points_file", type=click.Path(exists=True, dir_okay=False, path_type=Path))
@click.option("--model-dir", type=click.Path(file_okay=False, path_type=Path), default=None,
              help="run directory or shipped model folder (default: the shipped 6-DoF model)")
@click.option("--samples", type=click.IntRange(min=0), default=256, show_default=True,
              help="posterior samples to draw (0: MAP only)")
@click.option("--out", type=click.Path(dir_okay=False, path_type=Path), default=None,
              help="write the MAP grasp and samples to this .npz file")
@click.option("--seed", type=int, default=0, show_default=True)
def plan(points_file, model_dir, samples, out, seed) -> None:
    """Plan a grasp for a point cloud (.npy of shape (N, 3) in the workspace frame)."""
    import time

    import numpy as np

    from inference.models_store import load_trained

    points = np.load(points_file)
    trained = load_trained(model_dir)
    t0 = time.perf_counter()
    post = trained.posterior(points)
    res = post.map(seed=seed, return_all=True)
    t_map = time.perf_counter() - t0
    click.echo("MAP grasp (x, q): " + " ".join(f"{v:.4f}" for v in res["grasp"].tolist()))
    click.echo(f"log posterior {float(res['log_prob']):.3f}; planning time {t_map:.3f} s")
    arrays = {"grasp": res["grasp"].numpy(), "ranked": res["grasps"].numpy(),
              "plan_seconds": np.array(t_map)}
    if samples:
        chains = min(32, samples)
        draws = -(-samples // chains)
        sites = post.sample(draws, num_chains=chains, warmup_steps=60, seed=seed)
        from inference.posterior import sites_to_grasps

        arrays["samples"] = sites_to_grasps(sites["x"], sites["q"])[:samples].numpy()
        click.echo(f"{len(arrays['samples'])} posterior samples drawn")
    if out is not None:
        out.parent.mkdir(parents=True, exist_ok=True)
        tmp = out.with_name(out.name + ".tmp.npz")
        np.savez(tmp, **arrays)
        tmp.replace(out)
        click.echo(f"written to {out}")


_PLANNERS = ("map6", "map6-topdown", "map4", "sample6", "best-uniform", "best-p0", "heuristic")


def _make_planner(name: str, model_dir: Path | None, model_dir_4dof: Path | None,
                  collision_check: bool = False):
    planner = _make_base_planner(name, model_dir, model_dir_4dof)
    if collision_check:
        from sbi_grasp.collision import CollisionCheckedPlanner

        planner = CollisionCheckedPlanner(planner)
    return planner


def _make_base_planner(name: str, model_dir: Path | None, model_dir_4dof: Path | None):
    from inference.models_store import load_trained
    from inference.planner import (
        BestOfProposalPlanner,
        HeuristicPlanner,
        MapPlanner,
        PosteriorSamplePlanner,
    )

    if name == "heuristic":
        return HeuristicPlanner()
    if name == "map4":
        t = load_trained(model_dir_4dof, model="topdown_4dof")
        return MapPlanner(t.occupancy, t.ratios, t.model, name="MAP 4-DoF")
    if name == "map6-topdown":
        t = load_trained(None, model="packed_6dof_topdown")
        return MapPlanner(t.occupancy, t.ratios, t.model, name="MAP 6-DoF (approach prior)")
    t = load_trained(model_dir, model="packed_6dof")
    if name == "map6":
        return MapPlanner(t.occupancy, t.ratios, t.model, name="MAP 6-DoF")
    if name == "sample6":
        return PosteriorSamplePlanner(t.occupancy, t.ratios, t.model,
                                      name="posterior sample 6-DoF")
    proposal = "uniform" if name == "best-uniform" else "p0"
    return BestOfProposalPlanner(t.occupancy, t.ratios, t.model, proposal=proposal,
                                 name=f"best of {proposal} (6-DoF posterior)")


@main.command()
@click.option("--planner", "planners", type=click.Choice(_PLANNERS), multiple=True,
              default=("map6", "heuristic"), show_default=True)
@click.option("--rounds", type=click.IntRange(min=1), default=100, show_default=True)
@click.option("--seeds", type=click.IntRange(min=1), default=1, show_default=True)
@click.option("--n-objects", type=click.IntRange(min=1), default=5, show_default=True)
@click.option("--objects", default=None,
              help="evaluation objects (default: $SBI_GRASP_OBJECTS, else the embedded set); "
                   "the 'test' split is used")
@click.option("--max-failures", type=click.IntRange(min=1), default=2, show_default=True,
              help="consecutive failed attempts that end a round (VGN: 2; the paper: 3)")
@click.option("--placement-attempts", type=click.IntRange(min=1), default=12, show_default=True)
@click.option("--model-dir", type=click.Path(file_okay=False, path_type=Path), default=None)
@click.option("--model-dir-4dof", type=click.Path(file_okay=False, path_type=Path), default=None)
@click.option("--require-reachability", is_flag=True,
              help="also run every planner behind the arm's IK and path check (Panda arm), and "
                   "report both")
@click.option("--collision-check", is_flag=True,
              help="also run every planner with its candidates checked against the observed "
                   "cloud and the table (predicted-free first), and report both")
@click.option("--workers", type=click.IntRange(min=1), default=1, show_default=True,
              help="processes running (planner, seed) pairs side by side; results are the "
                   "same as with one")
@click.option("--out", type=click.Path(dir_okay=False, path_type=Path), default=None,
              help="write every round's record to this JSON file (rewritten as planners finish)")
def evaluate(planners, rounds, seeds, n_objects, objects, max_failures, placement_attempts,
             model_dir, model_dir_4dof, require_reachability, collision_check, workers,
             out) -> None:
    """Clutter removal in the packed scenario (Table I): GSR, DR and planning time."""
    import json

    import numpy as np

    from sbi_grasp.evaluation import ClutterConfig

    config = ClutterConfig(n_objects=n_objects, rounds=rounds, objects=objects,
                           max_consecutive_failures=max_failures,
                           placement_attempts=placement_attempts)
    variants = []  # (key, planner name, collision check, reachability)
    for name in planners:
        for checked in ([False, True] if collision_check else [False]):
            key = f"{name}+cc" if checked else name
            variants.append((key, name, checked, False))
            if require_reachability:
                variants.append((f"{key}+reach", name, checked, True))
    tasks = [(*v, s, config, model_dir, model_dir_4dof) for v in variants for s in range(seeds)]
    results: dict = {}
    done: dict[str, list] = {v[0]: [] for v in variants}

    def finish(key: str) -> None:
        runs = sorted(done[key], key=lambda r: r["seed"])
        gsr = np.array([r["result"]["gsr"] for r in runs]) * 100
        dr = np.array([r["result"]["dr"] for r in runs]) * 100
        t = np.array([r["result"]["plan_seconds_median"] for r in runs])
        results[key] = {"planner": runs[0]["planner"], "gsr_mean": gsr.mean(),
                        "gsr_std": gsr.std(), "dr_mean": dr.mean(), "dr_std": dr.std(),
                        "plan_seconds_median": float(np.median(t)),
                        "seeds": [r["result"] for r in runs]}
        first = [f for r in runs for f in (r["first_choice_reachable"] or [])]
        if runs[0]["first_choice_reachable"] is not None:
            results[key]["first_choice_reachable"] = (sum(first) / len(first) if first
                                                      else float("nan"))
        if out is not None:
            out.parent.mkdir(parents=True, exist_ok=True)
            tmp = out.with_name(out.name + ".tmp")
            tmp.write_text(json.dumps({"config": config.__dict__, "results": results},
                                      indent=2, default=float))
            tmp.replace(out)

    def collect(record: dict) -> None:
        done[record["key"]].append(record)
        if len(done[record["key"]]) == seeds:
            finish(record["key"])

    if workers == 1:
        for task in tasks:
            collect(_evaluate_seed(task, progress=True))
    else:
        import concurrent.futures
        import multiprocessing

        import torch
        from tqdm.auto import tqdm

        with concurrent.futures.ProcessPoolExecutor(
                max_workers=workers, mp_context=multiprocessing.get_context("spawn"),
                initializer=torch.set_num_threads,
                initargs=(torch.get_num_threads(),)) as pool:
            futures = [pool.submit(_evaluate_seed, task) for task in tasks]
            for fut in tqdm(concurrent.futures.as_completed(futures), total=len(futures),
                            desc="evaluate", unit="seed"):
                collect(fut.result())
    click.echo(f"{'planner':<34} {'GSR %':>14} {'DR %':>14} {'plan s':>8}")
    for key in done:
        r = results[key]
        reach = (f"  first choice reachable {100 * r['first_choice_reachable']:.0f} %"
                 if "first_choice_reachable" in r else "")
        click.echo(f"{r['planner']:<34} {r['gsr_mean']:6.1f} ± {r['gsr_std']:4.1f}  "
                   f"{r['dr_mean']:6.1f} ± {r['dr_std']:4.1f}  "
                   f"{r['plan_seconds_median']:8.3f}{reach}")
    click.echo(f"({rounds} rounds × {seeds} seeds, {n_objects} objects requested, "
               f"placement budget {placement_attempts}, {max_failures} consecutive failures "
               "end a round)")


def _evaluate_seed(task: tuple, progress: bool = False) -> dict:
    """One (planner variant, seed) of ``evaluate``; runs in a worker process when asked."""
    from sbi_grasp.evaluation import clutter_removal

    key, name, checked, reach, seed, config, model_dir, model_dir_4dof = task
    planner = _make_planner(name, model_dir, model_dir_4dof, checked)
    if reach:
        from sbi_grasp.reach import ReachablePlanner, panda_arm

        planner = ReachablePlanner(planner, panda_arm(), max_candidates=3)
    result = clutter_removal(planner, config, seed=seed, progress=progress)
    first = None
    history = getattr(planner, "history", None)
    if history is not None:
        first = [h["first_choice_reachable"] for h in history
                 if h.get("first_choice_reachable") is not None]
    close = getattr(planner, "close", None)
    if close is not None:
        close()
    return {"key": key, "seed": seed, "planner": planner.name, "result": result.to_dict(),
            "first_choice_reachable": first}


@main.command()
@click.argument("run_dir", type=click.Path(exists=True, file_okay=False, path_type=Path))
@click.option("--out", type=click.Path(dir_okay=False, path_type=Path), default=None,
              help="HTML file to write (default: RUN_DIR/report.html)")
@click.option("--scene", "scene_index", type=click.IntRange(min=0), default=0, show_default=True,
              help="held-out scene shown in the posterior figure")
@click.option("--seed", type=int, default=0, show_default=True)
def report(run_dir, out, scene_index, seed) -> None:
    """Write the run's self-contained HTML report (coverage, Table II, figures, MCMC health)."""
    from diagnostics.report import build_report

    path = build_report(run_dir, out, scene_index=scene_index, seed=seed)
    click.echo(f"report written to {path}")


if __name__ == "__main__":
    main()
