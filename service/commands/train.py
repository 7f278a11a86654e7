"""``ftc train``: learn the library -- the nominal policy and one policy per requested fault -- and store it.

Each (fault, seed) is PPO from scratch with the one configuration (service.rl.training): by default
the runs of each worker train together as one cohort (``--engine cohort``), or each in its own SB3
``learn()`` (``--engine sb3``); in local worker processes (``--workers``) or on Ray
(``--ray-address auto|local|ADDR``). A policy already in
the library for the same fault, seed and configuration hash (which includes the step budget) is skipped
unless ``--force``. Only this process writes to the library, one transaction per finished policy, so an
interrupted run keeps every finished policy and leaves nothing half-written.
"""

from __future__ import annotations

import time
from typing import Annotated, Any

import typer

from service.vocabulary import Engine


def _parse_seeds(seed: int, seeds: str | None) -> list[int]:
    if not seeds:
        return [seed]
    try:
        values = [int(part) for part in seeds.split(",") if part.strip()]
    except ValueError:
        message = f"expected comma-separated integers, got {seeds!r}"
        raise typer.BadParameter(message, param_hint="--seeds") from None
    if not values:
        raise typer.BadParameter("give at least one seed", param_hint="--seeds")
    return sorted(set(values))


def _existing(store: Any, fault_key: str, seed: int, config_hash: str) -> Any:
    for record in store.list_policies(fault_key=fault_key):
        if (
            record.seed == seed
            and record.status == "active"
            and record.hyperparameters.get("config_hash") == config_hash
        ):
            return record
    return None


def train(
    faults: Annotated[str, typer.Option(help="'all', a category (valves50) or a list (0,5,9).")] = "all",
    steps: Annotated[
        int | None, typer.Option(min=500, help="PPO steps per policy (default: tuned).")
    ] = None,
    seed: Annotated[int, typer.Option(help="Seed of each run (resets and PPO randomness).")] = 0,
    seeds: Annotated[str | None, typer.Option(help="Several seeds, e.g. 0,1,2 (overrides --seed).")] = None,
    workers: Annotated[int, typer.Option(min=1, help="Local worker processes.")] = 2,
    ray_address: Annotated[
        str | None, typer.Option(help="Run on Ray: 'auto', 'local' (a fresh local instance) or an address.")
    ] = None,
    force: Annotated[
        bool, typer.Option("--force", help="Train again even when the library has the policy.")
    ] = False,
    engine: Annotated[
        Engine, typer.Option(help="'cohort': each worker's runs in lockstep (fast); 'sb3': one learn() each.")
    ] = Engine.COHORT,
) -> None:
    """Train the nominal policy and one policy per fault, and store them in the library."""
    from library_store import LibraryError, LibraryStore
    from service.rl.training import PPO_CONFIG, TrainJob, library_faults, train_many

    try:
        fault_list = library_faults(faults)
    except ValueError as exc:
        typer.echo(f"error: {exc}", err=True)
        raise typer.Exit(code=2) from None
    budget = int(steps if steps is not None else PPO_CONFIG["total_steps"])
    seed_list = _parse_seeds(seed, seeds)
    try:
        store = LibraryStore.open()
    except LibraryError as exc:
        typer.echo(f"error: {exc}", err=True)
        raise typer.Exit(code=1) from None

    jobs: list[TrainJob] = []
    with store:
        for fault in fault_list:
            for s in seed_list:
                job = TrainJob(fault=fault.to_dict(), seed=s, steps=budget, engine=engine.value)
                found = None if force else _existing(store, fault.key, s, job.config_hash)
                if found is not None:
                    typer.echo(f"skip  {fault.name:<12} seed {s}: policy {found.id} already in the library")
                    continue
                jobs.append(job)
        if not jobs:
            typer.echo("nothing to train: the library has every requested policy (use --force to retrain)")
            return
        where = f"Ray ({ray_address})" if ray_address else f"{workers} local worker(s)"
        restarts = int(PPO_CONFIG["restarts"])
        typer.echo(f"training {len(jobs)} policies, {budget} steps each"
                   + (f" (best of {restarts} runs on validation episodes)" if restarts > 1 else "")
                   + f", {engine} engine, on {where}")
        done_steps = [0] * len(jobs)
        total = budget * len(jobs)
        started = time.monotonic()
        last_print = [0.0]

        def on_progress(index: int, steps_done: int) -> None:
            done_steps[index] = min(steps_done, jobs[index].steps)
            now = time.monotonic()
            if now - last_print[0] >= 2.0:
                last_print[0] = now
                running = [
                    f"{jobs[i].name}:{100 * d // jobs[i].steps}%" for i, d in enumerate(done_steps)
                    if 0 < d < jobs[i].steps
                ]
                shown = " ".join(running) if len(running) <= 6 else f"{len(running)} policies learning"
                typer.echo(
                    f"  {100 * sum(done_steps) // total:3d}% overall, {now - started:6.1f} s"
                    + (f"  [{shown}]" if running else "")
                )

        finished = 0
        try:
            for index, result in train_many(jobs, workers=workers, ray_address=ray_address,
                                            on_progress=on_progress):
                job = jobs[index]
                done_steps[index] = job.steps
                record = store.add_policy(
                    result.artifact,
                    name=job.name,
                    fault=job.fault,
                    hyperparameters=job.hyperparameters(),
                    training=result.summary,
                    seed=job.seed,
                )
                finished += 1
                evaluation = result.summary["evaluation"]
                typer.echo(
                    f"[{finished}/{len(jobs)}] {job.name:<12} seed {job.seed}: policy {record.id}, "
                    f"return {evaluation['mean_return']:.1f} "
                    f"(deterministic, {evaluation['episodes']} episodes), "
                    f"{result.summary['wall_s']:.0f} s"
                )
        except KeyboardInterrupt:
            typer.echo(f"interrupted: {finished} of {len(jobs)} policies stored, none half-written", err=True)
            raise typer.Exit(code=130) from None
        except (RuntimeError, ConnectionError) as exc:
            typer.echo(f"error: {exc}", err=True)
            raise typer.Exit(code=1) from None
        typer.echo(f"done: {finished} policies in {time.monotonic() - started:.1f} s")


def register(app: typer.Typer) -> None:
    """Add ``ftc train`` to the CLI."""
    app.command("train")(train)
