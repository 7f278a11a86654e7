"""``ftc library distances``: how far apart the library's policies are (figures 4 and 5 of the paper).

The states come from the nominal policy flying the nominal plant (500 steps by default, seeded), as in
the paper. Every active library policy is compared on them; the matrix is normalised to [0, 1], drawn as
a heat map and embedded in two dimensions with classical MDS, with the fault categories marked.
"""

from __future__ import annotations

import json
from enum import StrEnum
from pathlib import Path
from typing import Annotated

import typer

from service.settings import BUFFER_STEPS
from service.vocabulary import DistanceMetric

#: ``--metric``: one of the distances, or ``all`` of them.
MetricChoice = StrEnum("MetricChoice", {**{m.name: m.value for m in DistanceMetric}, "ALL": "all"})


def distances(
    metric: Annotated[MetricChoice, typer.Option(help="The distance, or all of them.")] = MetricChoice.JSD,
    heatmap: Annotated[Path | None, typer.Option(help="Write the heat map (figure 4) here (PNG).")] = None,
    mds: Annotated[Path | None, typer.Option(help="Write the MDS embedding (figure 5) here (PNG).")] = None,
    steps: Annotated[
        int, typer.Option(min=1, help="Buffer length (nominal policy, nominal plant).")
    ] = BUFFER_STEPS,
    seed: Annotated[int, typer.Option(help="Seed of the buffer's episodes and action sampling.")] = 0,
    as_json: Annotated[bool, typer.Option("--json", help="Print JSON instead of a table.")] = False,
) -> None:
    """Pairwise distances between the library's policies, with figures."""
    from library_store import LibraryError, LibraryStore
    from service.reuse.buffer import collect_buffer
    from service.reuse.distances import (
        METRICS,
        distance_matrix,
        mds_embedding,
        normalise,
        plot_heatmap,
        plot_mds,
    )

    metrics = list(METRICS) if metric == "all" else [metric.value]
    try:
        with LibraryStore.open() as store:
            records = store.list_policies(status="active")
            if len(records) < 2:
                typer.echo("error: the library needs two or more active policies (run `ftc train`)", err=True)
                raise typer.Exit(code=1)
            nominal = [r for r in records if r.fault_key in (None, "nominal")]
            if not nominal:
                typer.echo("error: the library has no nominal policy (run `ftc train --faults 0`)", err=True)
                raise typer.Exit(code=1)
            models = [store.load_policy(r.id) for r in records]
    except LibraryError as exc:
        typer.echo(f"error: {exc}", err=True)
        raise typer.Exit(code=1) from None

    nominal_index = next(i for i, r in enumerate(records) if r.id == nominal[-1].id)
    buffer = collect_buffer(models[nominal_index], None, steps=steps, seed=seed)
    names = [f"{r.name}#{r.id}" for r in records]
    categories = [r.category or "nominal" for r in records]
    results: dict[str, dict] = {}
    for name in metrics:
        matrix = normalise(distance_matrix(models, buffer, name))
        coords = mds_embedding(matrix)
        results[name] = {"matrix": matrix.round(6).tolist(), "mds": coords.round(6).tolist()}
        suffix = "" if len(metrics) == 1 else f"-{name}"
        if heatmap is not None:
            path = heatmap.with_name(f"{heatmap.stem}{suffix}{heatmap.suffix or '.png'}")
            plot_heatmap(matrix, names, categories, path, title=f"Policy distances ({name}, normalised)")
            typer.echo(f"wrote {path}", err=as_json)
        if mds is not None:
            path = mds.with_name(f"{mds.stem}{suffix}{mds.suffix or '.png'}")
            plot_mds(coords, names, categories, path, title=f"MDS of policy distances ({name})")
            typer.echo(f"wrote {path}", err=as_json)
    if as_json:
        payload = {
            "policies": [
                {"id": r.id, "name": r.name, "category": c} for r, c in zip(records, categories, strict=True)
            ],
            "buffer": {"steps": steps, "seed": seed, "policy_id": records[nominal_index].id},
            "metrics": results,
        }
        typer.echo(json.dumps(payload, indent=2))
        return
    for name, result in results.items():
        source = records[nominal_index].id
        typer.echo(f"\n{name} (normalised to [0, 1]; buffer: {steps} steps of policy {source})")
        width = max(len(n) for n in names)
        typer.echo(" " * (width + 1) + " ".join(f"{r.id:>5}" for r in records))
        for label, row in zip(names, result["matrix"], strict=True):
            typer.echo(f"{label:<{width}} " + " ".join(f"{v:5.2f}" for v in row))


def register(library_app: typer.Typer) -> None:
    """Add ``distances`` to the ``ftc library`` group."""
    library_app.command("distances")(distances)
