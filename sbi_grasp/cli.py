"""The ``sbi-grasp`` command line. Commands import what they need lazily, inside themselves."""

from __future__ import annotations

import math
from pathlib import Path

import click

__all__ = ["main"]

_DEBUG = "sbi_grasp.debug"


def _one_line(err: BaseException) -> str:
    """An exception as one line: its message, named by its type unless the type is generic."""
    message = " ".join(str(err).split())
    if isinstance(err, KeyError | IndexError | AttributeError | NameError) or not message:
        message = f"{type(err).__name__}: {message}".rstrip(": ")
    if not isinstance(err, ValueError | OSError | ImportError | RuntimeError):
        message += " (rerun with --debug for the traceback)"
    return message


def _import_pybullet_quietly() -> None:
    """Import pybullet with file descriptor 2 on the null device: its C module prints its build
    time on stderr when imported, a line that reads like an error and is none."""
    import os
    import sys

    if "pybullet" in sys.modules:
        return
    sys.stderr.flush()
    saved = os.dup(2)
    null = os.open(os.devnull, os.O_WRONLY)
    try:
        os.dup2(null, 2)
        import pybullet  # noqa: F401
    except ImportError:
        pass  # the command that needs it reports it
    finally:
        os.dup2(saved, 2)
        os.close(saved)
        os.close(null)


class _Commands(click.Group):
    """A command group whose every command's error ends the process with one line on stderr,
    ``Error: <problem>``, and exit status 1; ``--debug`` (or ``SBI_GRASP_DEBUG=1``) lets the
    exception and its traceback through instead."""

    def invoke(self, ctx: click.Context):
        _import_pybullet_quietly()
        try:
            return super().invoke(ctx)
        except (click.ClickException, click.exceptions.Exit, click.Abort):
            raise
        except Exception as err:
            if ctx.meta.get(_DEBUG):
                raise
            raise click.ClickException(_one_line(err)) from err


def _set_debug(ctx: click.Context, _param: click.Parameter, value: bool) -> None:
    ctx.meta[_DEBUG] = bool(value)


@click.group(cls=_Commands, context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(package_name="sbi-grasp")
@click.option("--debug", is_flag=True, envvar="SBI_GRASP_DEBUG", expose_value=False,
              is_eager=True, callback=_set_debug,
              help="show the full traceback of an error (also: SBI_GRASP_DEBUG=1); without "
                   "it an error is one line, 'Error: <problem>'")
@click.option("--threads", type=click.IntRange(min=1), default=1, show_default=True,
              envvar="SBI_GRASP_THREADS",
              help="torch threads of this process: the MAP's prior draws and ranking use "
                   "them (its refinement steps always run on one), as do HMC and training; "
                   "more threads than free cores oversubscribe a busy machine")
@click.option("--device", type=click.Choice(["cpu", "cuda"]), default="cpu", show_default=True,
              envvar="SBI_GRASP_DEVICE",
              help="where train, plan, evaluate and calibrate keep networks, planes, "
                   "candidates and chains (the simulator stays on the CPU); cuda needs a GPU")
def main(threads: int, device: str) -> None:
    """Grasp planning by simulation-based Bayesian inference."""
    import os

    import torch

    if device == "cuda" and not torch.cuda.is_available():
        raise click.UsageError("--device cuda: CUDA is not available on this machine")
    # Commands read it from the context; worker processes and load_trained's default from
    # the environment.
    click.get_current_context().ensure_object(dict)["device"] = device
    os.environ["SBI_GRASP_DEVICE"] = device

    torch.set_num_threads(threads)


@main.command()
@click.option("--scenes", type=click.IntRange(min=1), default=8, show_default=True,
              help="packed scenes to build, observe and grasp")
@click.option("--grasps-per-scene", type=click.IntRange(min=1), default=100, show_default=True,
              help="grasps drawn from the proposal and executed on each settled scene")
@click.option("--proposal", type=click.Choice(["uniform", "topdown"]), default="uniform",
              show_default=True, help="where the grasps come from")
@click.option("--out", type=click.Path(file_okay=False, path_type=Path), required=True,
              help="dataset folder: dataset.json and HDF5 shards (rerun to resume)")
@click.option("--workers", type=click.IntRange(min=1), default=1, show_default=True,
              help="local processes (each keeps its own pybullet world); with --ray-address, "
                   "the number of Ray actors")
@click.option("--ray-address", default=None,
              help="run on a Ray cluster at this address ('auto', 'local', or host:port)")
@click.option("--seed", type=int, default=0, show_default=True,
              help="root seed; scene i draws from SeedSequence(seed, spawn_key=(i,))")
@click.option("--objects", default=None,
              help="folder of object URDFs (default: $SBI_GRASP_OBJECTS, else the embedded set)")
@click.option("--split", type=click.Choice(["train", "test", "heldout"]), default="train",
              show_default=True,
              help="which part of the object set scenes draw from: its train/ or test/ folder; "
                   "train leaves out the committed held-out objects, heldout keeps only them "
                   "(VGN pile/train); train refuses held-out and packed/test objects")
@click.option("--n-objects", type=click.IntRange(min=1), default=None,
              help="fixed object count (default N ~ Pois(4) + 1)")
@click.option("--scenes-per-shard", type=click.IntRange(min=1), default=4, show_default=True,
              help="scenes in each shard file, the unit of resumption and of parallel work")
@click.option("--depth-noise", type=click.Choice(["dex", "none"]), default="dex",
              show_default=True,
              help="depth camera noise: 'dex' (global scale and local additive noise) or none")
@click.option("--occupancy-uniform", type=click.IntRange(min=0), default=2048, show_default=True,
              help="uniform occupancy queries per scene")
@click.option("--occupancy-surface", type=click.IntRange(min=0), default=2048, show_default=True,
              help="near-surface occupancy queries per scene")
@click.option("--scenario", type=click.Choice(["packed", "pile", "mixed"]), default="packed",
              show_default=True, help="scene layout: packed upright objects, a dropped pile, or "
                                      "mixed (packed and pile scenes alternate)")
@click.option("--friction-prior", type=click.Choice(["robust", "paper"]), default="robust",
              show_default=True,
              help="range of the objects' friction: robust U(0.5, 2), which covers the "
                   "benchmark's 1.0 with margin, or the paper's U(1, 2); recorded in dataset.json")
def simulate(scenes, grasps_per_scene, proposal, out, workers, ray_address, seed, objects, split,
             n_objects, scenes_per_shard, depth_noise, occupancy_uniform,
             occupancy_surface, scenario, friction_prior) -> None:
    """Simulate a grasp dataset (resumable: rerun the same command to finish a killed run)."""
    from sbi_grasp.data.executors import executor_from_options
    from sbi_grasp.data.generate import SimulationConfig
    from sbi_grasp.data.generate import simulate as run

    config = SimulationConfig(
        scenes=scenes, grasps_per_scene=grasps_per_scene, proposal=proposal, seed=seed,
        objects=objects, split=split, n_objects=n_objects, scenes_per_shard=scenes_per_shard,
        depth_noise=depth_noise, occupancy_uniform=occupancy_uniform,
        occupancy_surface=occupancy_surface, scenario=scenario, friction_prior=friction_prior)
    root = run(config, out, executor=executor_from_options(workers, ray_address))
    click.echo(f"dataset written to {root}")


@main.command()
@click.option("--out", type=click.Path(file_okay=False, path_type=Path), default=Path("out/demo"),
              show_default=True, help="folder of the picture, scene.png")
@click.option("--seed", type=int, default=0, show_default=True,
              help="seed of the scene, the viewpoint, the noise and the planner")
@click.option("--objects", default=None, help="folder of object URDFs (default: embedded set)")
@click.option("--gui", is_flag=True, help="open the pybullet GUI (needs a display)")
@click.option("--save-view", type=click.Path(file_okay=False, path_type=Path), default=None,
              help="also write the noisy depth image (depth.npy in metres, depth.png in mm), "
                   "the intrinsics and the camera pose to this folder, as `plan --depth` reads "
                   "them")
@click.option("--planner", type=click.Choice(["model", "heuristic"]), default="model",
              show_default=True,
              help="the MAP of the shipped 6-DoF model (approach prior), or the heuristic")
@click.option("--model-dir", type=click.Path(file_okay=False, path_type=Path), default=None,
              help="a run directory or model folder instead of the shipped model")
def demo(out, seed, objects, gui, save_view, planner, model_dir) -> None:
    """Sample a packed scene, plan with the trained model, execute, and draw it all."""
    from sbi_grasp.demo import check_display, run_demo

    if gui:
        check_display()
    if planner == "heuristic":
        click.echo(run_demo(out, seed=seed, objects=objects, gui=gui, save_view=save_view))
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
                        posterior_samples=samples, save_view=save_view))


@main.command()
@click.option("--preset", type=click.Choice(["smoke", "default", "paper"]), default="default",
              show_default=True,
              help="sizes of the job: smoke (minutes, tests), default (one workstation), paper "
                   "(a cluster)")
@click.option("--rounds", type=click.IntRange(min=0), default=2, show_default=True,
              help="SNRE rounds, one ratio ensemble each; 0 trains the occupancy network only "
                   "(the prior p_0) and measures uniform and p_0 on held-out scenes; a later "
                   "run with more rounds in the same --run-dir adds them")
@click.option("--run-dir", type=click.Path(file_okay=False, path_type=Path), required=True,
              help="run directory (rerun the same command to resume)")
@click.option("--model", default="packed_6dof", show_default=True,
              help="model file in models/ (packed_6dof, topdown_4dof, or your fork)")
@click.option("--objects", default=None,
              help="folder of object URDFs (default: $SBI_GRASP_OBJECTS, else the embedded set)")
@click.option("--seed", type=int, default=0, show_default=True,
              help="root seed of every dataset and network of the run")
@click.option("--workers", type=click.IntRange(min=1), default=None,
              help="processes simulating the datasets (default: the preset's)")
@click.option("--ray-address", default=None,
              help="simulate the datasets on a Ray cluster at this address ('auto', 'local', "
                   "or host:port)")
@click.option("--occupancy-from", type=click.Path(exists=True, dir_okay=False), default=None,
              help="reuse a trained occupancy network checkpoint instead of training one")
@click.option("--scenario", type=click.Choice(["packed", "pile", "mixed"]), default="packed",
              show_default=True, help="scene layout of the simulated training data: packed, "
                                      "pile, or mixed (packed and pile scenes alternate)")
@click.option("--friction-prior", type=click.Choice(["robust", "paper"]), default=None,
              help="range of the objects' friction: robust U(0.5, 2) or the paper's U(1, 2) "
                   "(default: the preset's, robust for default and paper)")
def train(preset, rounds, run_dir, model, objects, seed, workers, ray_address,
          occupancy_from, scenario, friction_prior) -> None:
    """Train the occupancy network and SNRE rounds (inference.run_snre)."""
    from inference.snre import run_snre

    overrides = {"model": model, "objects": objects, "seed": seed,
                 "occupancy_from": occupancy_from, "scenario": scenario}
    if friction_prior is not None:
        overrides["friction_prior"] = friction_prior
    if workers is not None:
        overrides["workers"] = workers
    if ray_address is not None:
        overrides["ray_address"] = ray_address
    result = run_snre(rounds=rounds, preset=preset, run_dir=run_dir,
                      device=click.get_current_context().obj["device"], **overrides)
    for name, gsr in result.table_ii.items():
        click.echo(f"GSR of {name:>8}: {gsr:6.2f} %")
    if not any(Path(result.run_dir).glob("round-*/ratio.pt")):
        click.echo("no SNRE round trained: the run holds the occupancy network alone and plans "
                   "with the prior p_0; rerun with --rounds N to add ratio rounds")
    click.echo(f"run written to {result.run_dir}")


def _numbers(count: int, names: str):
    """A click callback parsing ``count`` comma-separated numbers (``names`` for messages)."""
    def parse(_ctx, param, value):
        if value is None:
            return None
        try:
            out = tuple(float(v) for v in value.replace(" ", "").split(","))
        except ValueError:
            out = ()
        if len(out) != count:
            raise click.BadParameter(f"expected {count} comma-separated numbers {names}, got "
                                     f"{value!r}", param=param)
        return out
    return parse


@main.command()
@click.argument("points_file", required=False,
                type=click.Path(exists=True, dir_okay=False, path_type=Path))
@click.option("--depth", "depth_file", type=click.Path(exists=True, dir_okay=False,
                                                        path_type=Path), default=None,
              help="plan from a depth image instead of a cloud: .npy in metres or 16-bit PNG "
                   "in millimetres, 0 where there is no reading; needs --intrinsics and "
                   "--camera-pose")
@click.option("--intrinsics", metavar="FX,FY,CX,CY", default=None,
              callback=_numbers(4, "fx,fy,cx,cy"),
              help="pinhole intrinsics of the depth image, in pixels (with --depth)")
@click.option("--camera-pose", metavar="X,Y,Z,QX,QY,QZ,QW", default=None,
              callback=_numbers(7, "x,y,z,qx,qy,qz,qw"),
              help="the camera in the workspace frame (metres, scalar-last quaternion; "
                   "OpenCV axes: x right, y down, z along the view) (with --depth)")
@click.option("--model-dir", type=click.Path(file_okay=False, path_type=Path), default=None,
              help="run directory or shipped model folder (default: the shipped 6-DoF model)")
@click.option("--samples", type=click.IntRange(min=0), default=256, show_default=True,
              help="posterior samples to draw (0: MAP only)")
@click.option("--out", type=click.Path(dir_okay=False, path_type=Path), default=None,
              help="write the MAP grasp and samples to this .npz file")
@click.option("--seed", type=int, default=0, show_default=True,
              help="seed of the cloud's resampling, the MAP and the sampler")
def plan(points_file, depth_file, intrinsics, camera_pose, model_dir, samples, out,
         seed) -> None:
    """Plan a grasp for a point cloud or a depth image.

    POINTS_FILE is a .npy array of shape (N, 3) in the workspace frame F_S (metres; origin at
    a corner of the 0.3 m workspace cube, table top at z = 0.05). Points outside the cube and
    on the table are dropped and the rest resampled to 2,048. With --depth, the package's
    perception makes that cloud from the image (depth-scale correction on the table, table
    removal, 2,048 points). `sbi-grasp demo --save-view DIR` writes an example of each.
    """
    import time

    import numpy as np

    from inference.models_store import load_trained
    from sbi_grasp.geometry import Workspace
    from sbi_grasp.perception import cloud_from_depth, prepare_cloud, read_cloud, read_depth

    rng = np.random.default_rng(seed)
    if depth_file is not None:
        if points_file is not None:
            raise click.UsageError("give a point cloud file or --depth, not both")
        missing = [n for n, v in (("--intrinsics", intrinsics), ("--camera-pose", camera_pose))
                   if v is None]
        if missing:
            raise click.UsageError(f"--depth needs {' and '.join(missing)}")
        points = cloud_from_depth(read_depth(depth_file), intrinsics, camera_pose, rng=rng)
    elif points_file is None:
        raise click.UsageError("give a point cloud file (POINTS_FILE) or --depth")
    else:
        if intrinsics is not None or camera_pose is not None:
            raise click.UsageError("--intrinsics and --camera-pose go with --depth")
        points = prepare_cloud(read_cloud(points_file), rng)
    trained = load_trained(model_dir, device=click.get_current_context().obj["device"])
    t0 = time.perf_counter()
    post = trained.posterior(points)
    res = post.map(seed=seed, return_all=True)
    t_map = time.perf_counter() - t0
    table = Workspace().table_height
    ranked, log_probs = res["grasps"].cpu(), res["log_probs"].cpu()
    above = ranked[:, 2] >= table
    if not bool(above.any()):
        raise click.ClickException(f"every refined MAP candidate lies below the table top "
                                   f"(z < {table} m): no grasp to return")
    ranked, log_probs = ranked[above], log_probs[above]
    click.echo("MAP grasp (x, q): " + " ".join(f"{v:.4f}" for v in ranked[0].tolist()))
    click.echo(f"log posterior {float(log_probs[0]):.3f}; planning time {t_map:.3f} s")
    arrays = {"grasp": ranked[0].numpy(), "ranked": ranked.numpy(), "points": points,
              "plan_seconds": np.array(t_map)}
    if samples:
        chains = min(32, samples)
        draws = -(-samples // chains)
        sites = post.sample(draws, num_chains=chains, warmup_steps=60, seed=seed)
        from inference.posterior import sites_to_grasps

        drawn = sites_to_grasps(sites["x"], sites["q"])[:samples].cpu().numpy()
        keep = drawn[:, 2] >= table
        arrays["samples"] = drawn[keep]
        below = int((~keep).sum())
        click.echo(f"{int(keep.sum())} posterior samples drawn"
                   + (f" ({below} below the table top left out)" if below else ""))
    if out is not None:
        out.parent.mkdir(parents=True, exist_ok=True)
        tmp = out.with_name(out.name + ".tmp.npz")
        np.savez(tmp, **arrays)
        tmp.replace(out)
        click.echo(f"written to {out}")


_PLANNERS = ("map6", "map6-ref", "map6-topdown", "map4", "sample6", "best-uniform", "best-p0",
             "heuristic", "oracle")


def _make_base_planner(name: str, model_dir: Path | None, model_dir_4dof: Path | None, *,
                       model_dir_topdown: Path | None = None, oracle_candidates: int = 50,
                       oracle_from: str | None = None):
    from inference.models_store import load_trained
    from inference.planner import (
        BestOfProposalPlanner,
        HeuristicPlanner,
        MapPlanner,
        PosteriorSamplePlanner,
    )

    if name == "heuristic":
        return HeuristicPlanner()
    if name == "oracle":
        from sbi_grasp.evaluation import OraclePlanner

        first = None
        if oracle_from is not None:
            first = _make_base_planner(oracle_from, model_dir, model_dir_4dof,
                                       model_dir_topdown=model_dir_topdown)
        return OraclePlanner(oracle_candidates, planner=first)
    if name == "map4":
        t = load_trained(model_dir_4dof, model="topdown_4dof")
        return MapPlanner(t.occupancy, t.ratios, t.model, name="MAP 4-DoF")
    if name == "map6-topdown":
        t = load_trained(model_dir_topdown, model="packed_6dof_topdown")
        return MapPlanner(t.occupancy, t.ratios, t.model, name="MAP 6-DoF (approach prior)")
    t = load_trained(model_dir, model="packed_6dof")
    if name == "map6":
        return MapPlanner(t.occupancy, t.ratios, t.model, name="MAP 6-DoF")
    if name == "map6-ref":  # the paper's settings: exact p_0 candidates, 100 steps
        return MapPlanner(t.occupancy, t.ratios, t.model, proposal="prior", num_steps=100,
                          patience=None, lr=0.01, trace_free=False,
                          name="MAP 6-DoF (paper settings)")
    if name == "sample6":
        return PosteriorSamplePlanner(t.occupancy, t.ratios, t.model,
                                      name="posterior sample 6-DoF")
    proposal = "uniform" if name == "best-uniform" else "p0"
    return BestOfProposalPlanner(t.occupancy, t.ratios, t.model, proposal=proposal,
                                 name=f"best of {proposal} (6-DoF posterior)")


#: The model folder option each planner reads (``None``: needs no model; a planner not listed
#: reads ``--model-dir``).
_MODEL_OPTION = {"map6": "--model-dir", "map6-ref": "--model-dir", "sample6": "--model-dir",
                 "best-uniform": "--model-dir", "best-p0": "--model-dir",
                 "map6-topdown": "--model-dir-topdown", "map4": "--model-dir-4dof",
                 "heuristic": None, "oracle": None}
#: The planners a ranker (``evaluate --ranker``) can reorder: those of ``--model-dir``.
_RANKED = tuple(p for p, option in _MODEL_OPTION.items() if option == "--model-dir")


class _ReachPerRound:
    """``ReachablePlanner`` reseeded at every round, so a round's IK and path draws depend on
    (seed, round, attempt) only: resumed and parallel runs give the same records."""

    def __init__(self, planner) -> None:
        from sbi_grasp.reach import ReachablePlanner, panda_arm

        self.inner = ReachablePlanner(planner, panda_arm(), max_candidates=3)
        self.name = self.inner.name
        self.last_info: dict = {}

    def start_round(self, seed: int, round_index: int) -> None:
        import numpy as np

        ss = np.random.SeedSequence(int(seed), spawn_key=(int(round_index), 4))
        self.inner.seed = int(ss.generate_state(1)[0])
        self.inner.history.clear()

    def plan(self, points, rng):
        grasps = self.inner.plan(points, rng)
        self.last_info = {"first_choice_reachable":
                          self.inner.history[-1].get("first_choice_reachable")}
        return grasps

    def close(self) -> None:
        close = getattr(self.inner.planner, "close", None)
        if close is not None:
            close()


class _VariantPlanners:
    """Builds the planner of an evaluation row (picklable, for worker processes)."""

    def __init__(self, model_dir, model_dir_4dof, model_dir_topdown, oracle_candidates,
                 oracle_from=None, backoff=None, twin_density=None, ranker=None,
                 ranker_clearance=None, ranker_min_score=None, vertical_copies=None,
                 width_check=False, empty_check=False) -> None:
        self.model_dir = model_dir
        self.empty_check = empty_check
        self.width_check = width_check
        self.vertical_copies = vertical_copies
        self.ranker_min_score = ranker_min_score
        self.ranker = ranker
        self.ranker_clearance = ranker_clearance
        self.twin_density = twin_density
        self.backoff = backoff
        self.model_dir_4dof = model_dir_4dof
        self.model_dir_topdown = model_dir_topdown
        self.oracle_candidates = oracle_candidates
        self.oracle_from = oracle_from

    def __call__(self, variant):
        planner = _make_base_planner(variant.planner, self.model_dir, self.model_dir_4dof,
                                     model_dir_topdown=self.model_dir_topdown,
                                     oracle_candidates=self.oracle_candidates,
                                     oracle_from=self.oracle_from)
        if variant.rank and self.vertical_copies:
            planner.vertical_copies = float(self.vertical_copies)
        if variant.collision_check:
            from sbi_grasp.collision import BACKOFF, EMPTY_POINTS, CollisionCheckedPlanner

            planner = CollisionCheckedPlanner(
                planner, backoff=BACKOFF if self.backoff is None else self.backoff,
                empty_points=EMPTY_POINTS if self.empty_check else 0)
        if variant.rank:
            from inference.ranker import RankedCheckedPlanner

            planner = RankedCheckedPlanner(planner, self.ranker,
                                           clearance_weight=self.ranker_clearance,
                                           min_score=self.ranker_min_score)
        if variant.collision_check and self.width_check:
            from sbi_grasp.collision import WidthCheckedPlanner

            planner = WidthCheckedPlanner(planner, candidates="passed")
        if variant.twin:
            from sbi_grasp.twin import TWIN_DENSITY, TwinCheckedPlanner

            density = TWIN_DENSITY if self.twin_density is None else self.twin_density
            planner = TwinCheckedPlanner(planner, density=density)
        if variant.reachability:
            planner = _ReachPerRound(planner)
        return planner


def _evaluation_variants(planners, collision_check: bool, require_reachability: bool,
                         checked_only: bool = False, twin: bool = False,
                         rank: bool = False) -> list:
    """The table's rows: every planner, and its checked / ranked / twin-checked / reachable
    variants (not the oracle, which tries its grasps in the simulator). ``checked_only`` keeps
    each planner's most checked rows only: those with the ranker when one is given (with and
    without the twin), else the twin's, else the checked one. The twin needs an occupancy
    network, the ranker the 6-DoF model of ``--model-dir``: neither has heuristic rows."""
    from sbi_grasp.evaluation import Variant

    variants = []
    for name in dict.fromkeys(planners):
        if name == "oracle":
            variants.append(Variant("oracle", name))
            continue
        twinned = twin and name != "heuristic"
        ranked = rank and name in _RANKED
        for checked in ([True] if checked_only else [False, True] if collision_check
                        else [False]):
            key = f"{name}+cc" if checked else name
            rows = [(key, False, False)]
            if checked:
                rows += [(f"{key}+rank", True, False)] if ranked else []
                rows += [(f"{k}+twin", r, True) for k, r, _ in list(rows)] if twinned else []
            if checked_only:
                top = max((r, t) for _, r, t in rows)
                rows = [row for row in rows if row[1] == top[0] and (top[0] or row[2] == top[1])]
            for k, with_rank, with_twin in rows:
                variants.append(Variant(k, name, checked, False, with_twin, with_rank))
                if require_reachability:
                    variants.append(Variant(f"{k}+reach", name, checked, True, with_twin,
                                            with_rank))
    return variants


def _check_model_options(planners, model_dirs: dict) -> None:
    """Refuse a model folder that no requested planner reads (it would be silently ignored)."""
    used = {_MODEL_OPTION.get(p, "--model-dir") for p in planners}
    for option, path in model_dirs.items():
        if path is not None and option not in used:
            readers = sorted(p for p, o in _MODEL_OPTION.items() if o == option)
            raise click.UsageError(
                f"{option} {path} is read by no requested planner ({', '.join(planners)}); it is "
                f"the model of {', '.join(readers)}")


@main.command()
@click.option("--planner", "planners", type=click.Choice(_PLANNERS), multiple=True,
              default=("map6", "heuristic"), show_default=True,
              help="planner to evaluate (repeat for several; the first is the reference of the "
                   "paired differences); 'oracle' tries candidates in the simulator: the ceiling")
@click.option("--rounds", type=click.IntRange(min=1), default=100, show_default=True,
              help="clutter-removal rounds per seed (one scene each)")
@click.option("--seeds", type=click.IntRange(min=1), default=1, show_default=True,
              help="number of root seeds; rounds of all seeds are pooled")
@click.option("--first-seed", type=click.IntRange(min=0), default=0, show_default=True,
              help="the seeds are first-seed … first-seed + seeds − 1")
@click.option("--n-objects", type=click.IntRange(min=1), default=5, show_default=True,
              help="objects requested per round")
@click.option("--objects", default=None,
              help="evaluation objects (default: $SBI_GRASP_OBJECTS, else the embedded set); "
                   "see --split")
@click.option("--split", type=click.Choice(["test", "heldout"]), default="test",
              show_default=True,
              help="evaluation split of --objects: its test/ folder (VGN packed/test), or "
                   "heldout, the committed unseen objects of VGN pile/train")
@click.option("--scenario", type=click.Choice(["packed", "pile"]), default="packed",
              show_default=True,
              help="scene layout: VGN's packed scenes, or a pile dropped into a box that is "
                   "then removed")
@click.option("--dynamics", type=click.Choice(["vgn", "prior"]), default="vgn",
              show_default=True,
              help="grasp dynamics: 'vgn', the benchmark's contact parameters (finger-object "
                   "friction 1.0, finger spinning friction 0.1, 20 N per finger), or 'prior', "
                   "friction and force drawn from p(z) as in training")
@click.option("--allow-contact", is_flag=True,
              help="VGN's clutter-removal contact rule: a hand that touches something on the "
                   "approach stops and still closes (default: strict, such a grasp fails)")
@click.option("--max-failures", type=click.IntRange(min=1), default=2, show_default=True,
              help="consecutive failed attempts that end a round (VGN: 2; the paper: 3)")
@click.option("--placement-attempts", type=click.IntRange(min=1), default=12, show_default=True,
              help="placement budget of a packed scene (VGN: 12)")
@click.option("--model-dir", type=click.Path(file_okay=False, path_type=Path), default=None,
              help="run directory or model folder of the 6-DoF planners map6, map6-ref, "
                   "sample6, best-uniform, best-p0 (default: the shipped packed_6dof)")
@click.option("--model-dir-topdown", type=click.Path(file_okay=False, path_type=Path),
              default=None,
              help="run directory or model folder of map6-topdown (default: the shipped "
                   "packed_6dof_topdown)")
@click.option("--model-dir-4dof", type=click.Path(file_okay=False, path_type=Path), default=None,
              help="run directory or model folder of map4 (default: the shipped topdown_4dof)")
@click.option("--oracle-candidates", type=click.IntRange(min=1), default=50, show_default=True,
              help="candidates the oracle tries per view")
@click.option("--oracle-from", type=click.Choice([p for p in _PLANNERS if p != "oracle"]),
              default=None,
              help="the oracle tries this planner's ranked candidates first (default: the "
                   "heuristic's and its own top-down and random ones only)")
@click.option("--require-reachability", is_flag=True,
              help="also run every planner behind the arm's IK and path check (Panda arm), and "
                   "report both")
@click.option("--collision-check", is_flag=True,
              help="also run every planner with its candidates checked against the observed "
                   "cloud, the completed shapes and the table (predicted-free first, flagged "
                   "ones backed off along their approach), and report both")
@click.option("--checked-only", is_flag=True,
              help="with --collision-check: run only each planner's most checked row (with "
                   "--twin-check its twin row; half the time when the others are already known)")
@click.option("--backoff", type=click.FloatRange(min=0.0, max=0.1), default=0.03,
              show_default=True,
              help="with --collision-check: how far (m) a flagged candidate may be moved back "
                   "along its approach axis to a predicted-free pose (0: reorder only)")
@click.option("--twin-check", is_flag=True,
              help="with --collision-check: also run every checked planner that has an "
                   "occupancy network with its candidates tried first in a physics twin of "
                   "the view (convex hulls of the completed shapes); those that lift something "
                   "there go first")
@click.option("--twin-density", type=click.FloatRange(min=50.0, max=5000.0), default=None,
              help="with --twin-check: density (kg/m³) that gives the twin's shapes their mass "
                   "(default: 500)")
@click.option("--ranker", default=None,
              help="with --collision-check: also run the 6-DoF planners with their checked "
                   "candidates reordered by a ranking ensemble: 'shipped' (the one for the "
                   "shipped packed_6dof) or a file of python -m inference.ranker train; rows "
                   "P+cc+rank, and P+cc+rank+twin with --twin-check")
@click.option("--ranker-clearance", type=click.FloatRange(min=0.0, max=10.0), default=None,
              help="with --ranker: weight of the clearance term, log(1 + cloud points within "
                   "5 mm of the swept hand), against the ranker's log ratio (default 0.3; 0 "
                   "orders by the ranker alone)")
@click.option("--vertical-copies", type=click.FloatRange(min=0.0, max=89.0), default=None,
              help="with --ranker: the MAP planners' candidates that approach within this many "
                   "degrees of straight down also get an exactly top-down copy (same TCP, "
                   "closing axis made horizontal), and the ranker chooses among them all "
                   "(default: none)")
@click.option("--width-check", is_flag=True,
              help="with --collision-check: the checked rows skip candidates whose object's "
                   "top, as the cloud shows it, is wider than the open hand (less 2 mm a "
                   "side) in every direction, and decline a view (ending the round) when "
                   "every candidate that passed the check is such (for packed scenes; in "
                   "piles it costs DR)")
@click.option("--empty-check", is_flag=True,
              help="with --collision-check: candidates with no cloud point between the open "
                   "fingers (they close, as far as the camera shows, on nothing) do not pass "
                   "the check and come last")
@click.option("--ranker-min-score", type=float, default=None,
              help="with --ranker: the planner declines a view whose first choice scores "
                   "below this (or has no candidate the check passed), which ends the round, "
                   "as VGN's quality threshold does (default: never declines; choose it on "
                   "training objects with benchmarks/bench_abstain.py)")
@click.option("--workers", type=click.IntRange(min=1), default=1, show_default=True,
              help="processes running (planner, seed) pairs side by side; results are the "
                   "same as with one")
@click.option("--out", type=click.Path(dir_okay=False, path_type=Path), default=None,
              help="JSON summary with every attempt, rewritten as rounds finish; finished "
                   "rounds are kept in a folder beside it (eval.json: eval.rounds/), so "
                   "rerunning the command resumes (default: out/evaluate/<digest of the "
                   "settings>.json)")
@click.option("--per-object", is_flag=True,
              help="also print, per object name, how often each planner removed it of the "
                   "times it was placed, and the objects never removed (always in the JSON)")
def evaluate(planners, rounds, seeds, first_seed, n_objects, objects, split, scenario, dynamics,
             allow_contact, max_failures, placement_attempts, model_dir, model_dir_topdown,
             model_dir_4dof, oracle_candidates, oracle_from, require_reachability,
             collision_check, checked_only, twin_check, twin_density, ranker, ranker_clearance,
             vertical_copies, width_check, empty_check, ranker_min_score, backoff, workers, out,
             per_object) -> None:
    """Clutter removal (Table I): GSR and DR with 95 % intervals, paired against the first
    planner, and planning time (rerun the same command to resume)."""
    from sbi_grasp.evaluation import ClutterConfig, ConfigMismatchError, default_out, format_table
    from sbi_grasp.evaluation import run_evaluation as run
    from sbi_grasp.sim.gripper import panda_hand

    planners = tuple(dict.fromkeys(planners))
    readers = planners + ((oracle_from,) if oracle_from and "oracle" in planners else ())
    if oracle_from is not None and "oracle" not in planners:
        raise click.UsageError("--oracle-from is an option of --planner oracle, which is not "
                               "requested")
    _check_model_options(readers, {"--model-dir": model_dir,
                                    "--model-dir-topdown": model_dir_topdown,
                                    "--model-dir-4dof": model_dir_4dof})
    config = ClutterConfig(n_objects=n_objects, rounds=rounds, objects=objects, split=split,
                           max_consecutive_failures=max_failures,
                           placement_attempts=placement_attempts, scenario=scenario,
                           dynamics=dynamics, allow_contact=allow_contact)
    if checked_only and not collision_check:
        raise click.UsageError("--checked-only is an option of --collision-check, which is not "
                               "given")
    if twin_check and not collision_check:
        raise click.UsageError("--twin-check is an option of --collision-check, which is not "
                               "given")
    if twin_density is not None and not twin_check:
        raise click.UsageError("--twin-density is an option of --twin-check, which is not given")
    if ranker_clearance is not None and ranker is None:
        raise click.UsageError("--ranker-clearance weighs a term of --ranker, which is not given")
    if vertical_copies is not None and ranker is None:
        raise click.UsageError("--vertical-copies adds candidates for --ranker to choose among, "
                               "which is not given")
    copyless = sorted(set(planners) & set(_RANKED) - {"map6", "map6-ref"})
    if vertical_copies is not None and copyless:
        raise click.UsageError(f"--vertical-copies adds candidates to the MAP planners (map6, "
                               f"map6-ref) only, not to {', '.join(copyless)}")
    if width_check and not collision_check:
        raise click.UsageError("--width-check is an option of --collision-check, which is not "
                               "given")
    if empty_check and not collision_check:
        raise click.UsageError("--empty-check is an option of --collision-check, which is not "
                               "given")
    if width_check and scenario == "pile":
        click.echo("warning: --width-check reads the top under a grasp as one object; in pile "
                   "scenes touching objects' tops read as one wide top, and declined views "
                   "leave objects on the table (BENCHMARKS.md, 'Objects wider than the hand')",
                   err=True)
    if ranker_min_score is not None and ranker is None:
        raise click.UsageError("--ranker-min-score is a threshold on --ranker's score, which "
                               "is not given")
    if ranker_min_score is not None and not math.isfinite(ranker_min_score):
        raise click.BadParameter(f"{ranker_min_score} is not a finite score",
                                 param_hint="--ranker-min-score")
    if ranker is not None and not collision_check:
        raise click.UsageError("--ranker is an option of --collision-check, which is not given")
    if ranker is not None and not set(planners) & set(_RANKED):
        raise click.UsageError(f"--ranker reorders the planners {', '.join(_RANKED)}; none is "
                               "requested")
    if ranker is not None:
        from inference.ranker import CLEARANCE_WEIGHT, load_ranker, shipped_ranker

        ranker = shipped_ranker() if ranker == "shipped" else Path(ranker)
        ranker_clearance = CLEARANCE_WEIGHT if ranker_clearance is None else ranker_clearance
        if not ranker.is_file():
            raise click.BadParameter(f"no ranker file {ranker}", param_hint="--ranker")
        try:
            load_ranker(ranker)
        except Exception as err:  # noqa: BLE001 - any unreadable file is the user's input
            raise click.BadParameter(f"{ranker} is not a ranking ensemble: {err}",
                                     param_hint="--ranker") from err
    variants = _evaluation_variants(planners, collision_check, require_reachability,
                                    checked_only, twin_check, ranker is not None)

    def path(p):
        return None if p is None else str(Path(p).resolve())

    stamp = {"model_dir": path(model_dir), "model_dir_topdown": path(model_dir_topdown),
             "model_dir_4dof": path(model_dir_4dof), "oracle_candidates": oracle_candidates,
             "hand": str(panda_hand().urdf)}
    if oracle_from is not None:
        stamp["oracle_from"] = oracle_from
    if collision_check:
        stamp["backoff"], stamp["backoff_order"] = backoff, "shortest move first"
        if width_check:
            from sbi_grasp.collision import MAX_TOP_WIDTH

            stamp["width_check"] = {"max_width": MAX_TOP_WIDTH}
        if empty_check:
            from sbi_grasp.collision import EMPTY_POINTS

            stamp["empty_check"] = {"min_points": EMPTY_POINTS}
    if twin_check:
        from sbi_grasp.twin import TWIN_DENSITY, TWIN_VOXEL

        twin_density = TWIN_DENSITY if twin_density is None else twin_density
        stamp["twin"] = {"voxel": TWIN_VOXEL, "density": twin_density}
    if ranker is not None:
        import hashlib

        from inference.ranker import CLEARANCE_MARGIN

        stamp["ranker"] = {"path": path(ranker),
                           "sha256": hashlib.sha256(ranker.read_bytes()).hexdigest()[:16],
                           "clearance_margin": CLEARANCE_MARGIN,
                           "clearance_weight": ranker_clearance}
        if ranker_min_score is not None:
            stamp["ranker"]["min_score"] = ranker_min_score
        if vertical_copies is not None:
            stamp["ranker"]["vertical_copies"] = vertical_copies
    out = default_out(config, stamp) if out is None else out
    factory = _VariantPlanners(model_dir, model_dir_4dof, model_dir_topdown, oracle_candidates,
                               oracle_from, backoff, twin_density, path(ranker), ranker_clearance,
                               ranker_min_score, vertical_copies, width_check, empty_check)
    try:
        summary = run(variants, config, range(first_seed, first_seed + seeds), factory, out=out,
                      stamp=stamp, workers=workers, extra={"models": stamp})
    except ConfigMismatchError as err:
        raise click.ClickException(str(err)) from err
    for line in format_table(summary):
        click.echo(line)
    if per_object:
        from sbi_grasp.evaluation import format_per_object

        for line in format_per_object(summary):
            click.echo(line)
    click.echo(f"written to {out} (rerun the command to resume or extend it)")


@main.command()
@click.argument("run_dir", type=click.Path(exists=True, file_okay=False, path_type=Path))
@click.option("--out", type=click.Path(dir_okay=False, path_type=Path), default=None,
              help="HTML file to write (default: RUN_DIR/report.html)")
@click.option("--scene", "scene_index", type=click.IntRange(min=0), default=0, show_default=True,
              help="held-out scene shown in the posterior figure")
@click.option("--seed", type=int, default=0, show_default=True,
              help="seed of the calibration and of the shown scene's sampler and MAP")
def report(run_dir, out, scene_index, seed) -> None:
    """Write the run's self-contained HTML report (coverage, Table II, figures, MCMC health)."""
    from diagnostics.report import build_report

    path = build_report(run_dir, out, scene_index=scene_index, seed=seed)
    click.echo(f"report written to {path}")


def _int_list(value: str | None, hint: str) -> list[int] | None:
    """``"1,2,3"`` as ``[1, 2, 3]`` (``None`` stays ``None``); else a usage error for ``hint``."""
    if value is None:
        return None
    try:
        return [int(v) for v in value.split(",")]
    except ValueError as err:
        raise click.BadParameter(f"expected comma-separated integers, got {value!r}",
                                 param_hint=hint) from err


@main.command()
@click.option("--model", default=None,
              help="a shipped model (packed_6dof, packed_6dof_topdown, topdown_4dof); "
                   "default packed_6dof")
@click.option("--model-dir", type=click.Path(exists=True, file_okay=False, path_type=Path),
              default=None, help="an SNRE run directory or an exported model folder")
@click.option("--objects", default=None,
              help="folder of object URDFs, its test split is used (default: $SBI_GRASP_OBJECTS "
                   "or the embedded set)")
@click.option("--scenes", type=click.IntRange(min=1), default=100, show_default=True,
              help="fresh held-out scenes")
@click.option("--seed", type=int, default=0, show_default=True,
              help="fixes the scenes, the truths and the samplers")
@click.option("--out", type=click.Path(file_okay=False, path_type=Path), required=True,
              help="output folder (rerun the same command to resume)")
@click.option("--grasps", default=None,
              help="grasps per scene drawn from each round's proposal, comma-separated "
                   "(default 4000 for p0, 240 for later rounds)")
@click.option("--samples", "m_samples", type=click.IntRange(min=2), default=32,
              show_default=True, help="posterior samples per scene and variant")
@click.option("--chains", "num_chains", type=click.IntRange(min=1), default=32,
              show_default=True, help="GeodesicHMC chains per scene and variant (as many as "
                                      "--samples: one draw per chain after warm-up)")
@click.option("--warmup", "warmup_steps", type=click.IntRange(min=0), default=50,
              show_default=True)
@click.option("--leapfrog-steps", "num_steps", type=click.IntRange(min=1), default=6,
              show_default=True)
@click.option("--members/--no-members", default=True, show_default=True,
              help="also score every ensemble member alone")
@click.option("--control-truths", type=click.IntRange(min=0), default=16, show_default=True,
              help="exact p0 truths per scene for the sampler control (0: none)")
@click.option("--rounds", "round_list", default=None,
              help="rounds to check, comma-separated (default: all of the model's)")
def calibrate(model, model_dir, objects, scenes, seed, out, grasps, m_samples, num_chains,
              warmup_steps, num_steps, members, control_truths, round_list) -> None:
    """Expected coverage of a trained model on fresh held-out scenes (coverage.json/.png)."""
    import numpy as np

    from diagnostics.calibrate import calibrate as run_calibration

    if model is not None and model_dir is not None:
        raise click.UsageError("give --model or --model-dir, not both")
    counts = _int_list(grasps, "--grasps")
    rounds = _int_list(round_list, "--rounds")
    result = run_calibration(model_dir, model or "packed_6dof", objects=objects, scenes=scenes,
                             seed=seed, out=out, grasps=counts, m_samples=m_samples,
                             num_chains=num_chains, warmup_steps=warmup_steps,
                             num_steps=num_steps, members=members,
                             control_truths=control_truths, rounds=rounds)
    for r in result["rounds"]:
        e, c = r["ensemble"], r["control"]
        line = f"round {r['round']}: {r['truths']} truths in {r['scenes_with_truths']} scenes"
        if e:
            members_area = [m["signed_area"] for m in r["members"] if m]
            lo, hi = e.get("signed_area_interval", (float("nan"),) * 2)
            v = e.get("verdict", {})
            state = ("calibrated" if v.get("calibrated") else
                     "not overconfident" if v.get("not_overconfident") else "overconfident")
            line += (f"; ensemble signed area {e['signed_area']:+.3f} [{lo:+.3f}, {hi:+.3f}], "
                     f"{state} (diagonal outside the "
                     f"pointwise band at {len(e['diagonal_outside_band'])} levels, the "
                     f"simultaneous band at "
                     f"{len(e['simultaneous_band']['diagonal_outside'])})")
            if members_area:
                line += f"; members' mean {np.mean(members_area):+.3f}"
        if c:
            line += (f"; sampler control {c['signed_area']:+.3f} (outside at "
                     f"{len(c['diagonal_outside_band'])} / "
                     f"{len(c['simultaneous_band']['diagonal_outside'])} levels)")
        click.echo(line)
    click.echo(f"written to {out}/coverage.json and coverage.png")


if __name__ == "__main__":
    main()
