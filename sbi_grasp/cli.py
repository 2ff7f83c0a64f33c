"""The ``sbi-grasp`` command line. Commands import what they need lazily, inside themselves."""

from __future__ import annotations

from pathlib import Path

import click

__all__ = ["main"]


@click.group(context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(package_name="sbi-grasp")
def main() -> None:
    """Grasp planning by simulation-based Bayesian inference."""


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
def simulate(scenes, grasps_per_scene, proposal, out, workers, ray_address, seed, objects, split,
             n_objects, scenes_per_shard, depth_noise) -> None:
    """Simulate a grasp dataset (resumable: rerun the same command to finish a killed run)."""
    from sbi_grasp.data.executors import executor_from_options
    from sbi_grasp.data.generate import SimulationConfig
    from sbi_grasp.data.generate import simulate as run

    config = SimulationConfig(
        scenes=scenes, grasps_per_scene=grasps_per_scene, proposal=proposal, seed=seed,
        objects=objects, split=split, n_objects=n_objects, scenes_per_shard=scenes_per_shard,
        depth_noise=depth_noise)
    root = run(config, out, executor=executor_from_options(workers, ray_address))
    click.echo(f"dataset written to {root}")


@main.command()
@click.option("--out", type=click.Path(file_okay=False, path_type=Path), default=Path("out/demo"),
              show_default=True)
@click.option("--seed", type=int, default=0, show_default=True)
@click.option("--objects", default=None, help="folder of object URDFs (default: embedded set)")
@click.option("--gui", is_flag=True, help="open the pybullet GUI")
def demo(out, seed, objects, gui) -> None:
    """Build a packed scene, observe it, execute grasps and write a picture of it all."""
    from sbi_grasp.demo import run_demo

    summary = run_demo(out, seed=seed, objects=objects, gui=gui)
    click.echo(summary)
