"""The ``sbi-grasp`` command line. Commands import what they need lazily, inside themselves."""

from __future__ import annotations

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
@click.option("--model", default="packed_6dof", show_default=True,
              help="a shipped model, heuristic, or a run directory or model folder")
@click.option("--preset", default=None,
              help="the model's planner preset (default: its default preset, the best measured)")
@click.option("--samples/--no-samples", default=True, show_default=True,
              help="also draw posterior samples by GeodesicHMC in the picture (models only)")
def demo(out, seed, objects, gui, save_view, model, preset, samples) -> None:
    """Sample a packed scene, plan with a model's preset, execute the grasp, and draw it all:
    the chosen grasp, the candidates that passed the checks and those refused."""
    from inference.pipeline import load_planner
    from sbi_grasp.demo import check_display, run_demo

    if gui:
        check_display()
    try:
        planner = load_planner(model, preset)
    except FileNotFoundError as err:
        raise click.ClickException(f"{err}; or run `sbi-grasp demo --model heuristic`") from err

    def draw_samples(points):
        from inference.posterior import GraspPosterior, sites_to_grasps

        t = planner.model
        post = GraspPosterior(points, t.occupancy, t.ratios, model=t.model)
        s = post.sample(4, num_chains=32, warmup_steps=30, seed=seed)
        return sites_to_grasps(s["x"], s["q"]).double().cpu().numpy()

    click.echo(run_demo(out, seed=seed, objects=objects, gui=gui, planner=planner,
                        posterior_samples=draw_samples if samples and planner.model else None,
                        save_view=save_view))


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
@click.option("--model", default="packed_6dof", show_default=True,
              help="a shipped model (packed_6dof, packed_6dof_topdown, topdown_4dof), "
                   "heuristic, or a run directory or model folder")
@click.option("--preset", default=None,
              help="the model's planner preset (default: its default preset, the best "
                   "measured; packed_6dof has default for packed scenes, pile for piles, map, "
                   "map-paper, ...; see its planner.json)")
@click.option("--planner-file", type=click.Path(exists=True, dir_okay=False, path_type=Path),
              default=None, help="a file of one planner preset instead of --preset")
@click.option("--samples", type=click.IntRange(min=0), default=0, show_default=True,
              help="also draw this many posterior samples by GeodesicHMC (models only)")
@click.option("--out", type=click.Path(dir_okay=False, path_type=Path), default=None,
              help="write every field of the plan (grasp, candidates, passed, reason, score, "
                   "preset, preset_json, seconds, ...) and any samples to this .npz file")
@click.option("--seed", type=int, default=0, show_default=True,
              help="seed of the cloud's resampling, the planner and the sampler")
def plan(points_file, depth_file, intrinsics, camera_pose, model, preset, planner_file, samples,
         out, seed) -> None:
    """Plan a grasp for a point cloud or a depth image, with a model's planner preset.

    POINTS_FILE is a .npy array of shape (N, 3) in the workspace frame F_S (metres; origin at
    a corner of the 0.3 m workspace cube, table top at z = 0.05). Points outside the cube and
    on the table are dropped and the rest resampled to 2,048. With --depth, the package's
    perception makes that cloud from the image (depth-scale correction on the table, table
    removal, 2,048 points). `sbi-grasp demo --save-view DIR` writes an example of each.
    """
    import numpy as np

    from inference.pipeline import load_planner
    from sbi_grasp.perception import read_cloud, read_depth

    if depth_file is not None:
        if points_file is not None:
            raise click.UsageError("give a point cloud file or --depth, not both")
        missing = [n for n, v in (("--intrinsics", intrinsics), ("--camera-pose", camera_pose))
                   if v is None]
        if missing:
            raise click.UsageError(f"--depth needs {' and '.join(missing)}")
    elif points_file is None:
        raise click.UsageError("give a point cloud file (POINTS_FILE) or --depth")
    elif intrinsics is not None or camera_pose is not None:
        raise click.UsageError("--intrinsics and --camera-pose go with --depth")
    planner = load_planner(model, preset, preset_file=planner_file,
                           device=click.get_current_context().obj["device"])
    if depth_file is not None:
        res = planner.plan_depth(read_depth(depth_file), intrinsics, camera_pose, seed=seed)
    else:
        res = planner.plan(read_cloud(points_file), seed=seed)
    arrays = res.to_arrays()
    click.echo(f"planner {planner.name}: {len(res.candidates)} candidates, "
               f"{int(res.passed.sum())} passed; {res.seconds['total']:.3f} s")
    if res.grasp is not None:
        c = res.chosen
        score = f", score {res.score[c]:.3f}" if np.isfinite(res.score[c]) else ""
        click.echo("grasp (x, q): " + " ".join(f"{v:.4f}" for v in res.grasp))
        click.echo(f"candidate {c} ({res.stage[c]}{score}"
                   + (f", backed off {1000 * res.backoff[c]:.1f} mm" if res.backoff[c] > 0
                      else "") + ")")
    if samples:
        if planner.model is None:
            raise click.UsageError("--samples draws from a model's posterior; the heuristic "
                                   "has none")
        from inference.posterior import GraspPosterior, sites_to_grasps

        post = GraspPosterior(res.points, planner.model.occupancy, planner.model.ratios,
                              model=planner.model.model)
        chains = min(32, samples)
        sites = post.sample(-(-samples // chains), num_chains=chains, warmup_steps=60,
                            seed=seed)
        arrays["samples"] = sites_to_grasps(sites["x"], sites["q"])[:samples].cpu().numpy()
        click.echo(f"{len(arrays['samples'])} posterior samples drawn")
    if out is not None:
        out.parent.mkdir(parents=True, exist_ok=True)
        tmp = out.with_name(out.name + ".tmp.npz")
        np.savez(tmp, **arrays)
        tmp.replace(out)
        click.echo(f"written to {out}")
    if res.grasp is None:
        raise click.ClickException(f"no grasp: the planner declined the view ({res.declined})")


@main.command()
@click.option("--planner", "planners", multiple=True,
              default=("packed_6dof", "heuristic"), show_default=True,
              help="a row: MODEL[:PRESET] (packed_6dof, packed_6dof:map, topdown_4dof, a run "
                   "directory or model folder, ...), heuristic[:PRESET], a preset file (.json), "
                   "or oracle (tries candidates in the simulator: the ceiling); repeat for "
                   "several, the first is the reference of the paired differences")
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
@click.option("--oracle-candidates", type=click.IntRange(min=1), default=50, show_default=True,
              help="candidates the oracle tries per view")
@click.option("--oracle-from", default=None,
              help="a planner spec whose ranked candidates the oracle tries first (default: "
                   "the heuristic's and its own top-down and random ones only)")
@click.option("--workers", type=click.IntRange(min=1), default=1, show_default=True,
              help="processes running (planner, seed) pairs side by side; results are the "
                   "same as with one")
@click.option("--out", type=click.Path(dir_okay=False, path_type=Path), default=None,
              help="JSON summary with every attempt and every row's preset, rewritten as "
                   "rounds finish; finished rounds are kept in a folder beside it (eval.json: "
                   "eval.rounds/), so rerunning the command resumes (default: "
                   "out/evaluate/<digest of the settings>.json)")
@click.option("--per-object", is_flag=True,
              help="also print, per object name, how often each planner removed it of the "
                   "times it was placed, and the objects never removed (always in the JSON)")
def evaluate(planners, rounds, seeds, first_seed, n_objects, objects, split, scenario, dynamics,
             allow_contact, max_failures, placement_attempts, oracle_candidates, oracle_from,
             workers, out, per_object) -> None:
    """Clutter removal (Table I): GSR and DR with 95 % intervals, paired against the first
    planner, and planning time (rerun the same command to resume)."""
    from inference.pipeline import EvaluationPlanners
    from sbi_grasp.evaluation import ClutterConfig, ConfigMismatchError, default_out, format_table
    from sbi_grasp.evaluation import run_evaluation as run
    from sbi_grasp.sim.gripper import panda_hand

    if oracle_from is not None and "oracle" not in planners:
        raise click.UsageError("--oracle-from is an option of --planner oracle, which is not "
                               "requested")
    if oracle_from == "oracle":
        raise click.BadParameter("the oracle cannot try its own candidates first",
                                 param_hint="--oracle-from")
    config = ClutterConfig(n_objects=n_objects, rounds=rounds, objects=objects, split=split,
                           max_consecutive_failures=max_failures,
                           placement_attempts=placement_attempts, scenario=scenario,
                           dynamics=dynamics, allow_contact=allow_contact)
    factory = EvaluationPlanners(oracle_candidates, oracle_from)
    variants = factory.variants(planners)
    wide = [v.key for v in variants if (v.preset or {}).get("width_check")]
    if wide and scenario == "pile":
        click.echo(f"warning: the width check of {', '.join(wide)} reads the top under a "
                   "grasp as one object; in pile scenes touching objects' tops read as one "
                   "wide top, and declined views leave objects on the table (the pile preset "
                   "leaves the check out)", err=True)
    stamp = {"oracle_candidates": oracle_candidates, "hand": str(panda_hand().urdf)}
    if oracle_from is not None:
        stamp["oracle_from"] = oracle_from
    out = default_out(config, stamp) if out is None else out
    rows = {v.key: {"spec": v.planner, "preset": v.preset, "digest": v.digest}
            for v in variants}
    try:
        summary = run(variants, config, range(first_seed, first_seed + seeds), factory, out=out,
                      stamp=stamp, workers=workers, extra={"planners": rows})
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
              show_default=True, help="GeodesicHMC warm-up steps of every chain")
@click.option("--leapfrog-steps", "num_steps", type=click.IntRange(min=1), default=6,
              show_default=True, help="leapfrog steps of every GeodesicHMC transition")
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
