"""``ftc library``: look into the policy library, export and import SB3 policies, retire them.

Every command opens the library named by the settings (FTC_DATABASE_URL, or SQLite under FTC_DATA_DIR)
and refuses a database whose schema is not at head. Errors a user can cause end with one line on stderr
and a non-zero exit.
"""

from __future__ import annotations

import json
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any, TypeVar

import typer

if TYPE_CHECKING:
    from library_store import LibraryStore, PolicyRecord

app = typer.Typer(no_args_is_help=True, help="The policy library: list, show, export, import, retire.")

T = TypeVar("T")

JsonOpt = Annotated[bool, typer.Option("--json", help="Print JSON instead of a table.")]
PolicyIdArg = Annotated[int, typer.Argument(help="Policy id.")]


def _fail(message: str) -> typer.Exit:
    typer.echo(f"error: {message}", err=True)
    return typer.Exit(code=1)


@contextmanager
def _library() -> Iterator[LibraryStore]:
    """The library from the settings; user-caused errors become one line and exit code 1."""
    from library_store import LibraryError, LibraryStore

    try:
        store = LibraryStore.open()
    except LibraryError as exc:
        raise _fail(str(exc)) from exc
    try:
        yield store
    except LibraryError as exc:
        raise _fail(str(exc)) from exc
    finally:
        store.close()


def _run(action: Callable[[LibraryStore], T]) -> T:
    with _library() as store:
        return action(store)


def _row(record: PolicyRecord) -> dict[str, str]:
    mean_return = record.mean_return
    return {
        "id": str(record.id),
        "name": f"{record.name} v{record.version}",
        "fault": record.fault_name or "-",
        "parent": str(record.parent_id) if record.parent_id is not None else "-",
        "status": record.status,
        "created": record.created_at.strftime("%Y-%m-%d %H:%M:%S"),
        "size": f"{record.size / 1024:.1f} KiB",
        "mean return": f"{mean_return:.2f}" if mean_return is not None else "-",
    }


def _table(rows: list[dict[str, str]]) -> str:
    if not rows:
        return "(no policies)"
    columns = list(rows[0])
    widths = {c: max(len(c), *(len(r[c]) for r in rows)) for c in columns}
    lines = ["  ".join(c.ljust(widths[c]) for c in columns)]
    lines += ["  ".join(r[c].ljust(widths[c]) for c in columns) for r in rows]
    return "\n".join(line.rstrip() for line in lines)


def _echo_json(value: Any) -> None:
    typer.echo(json.dumps(value, indent=2, sort_keys=True))


@app.command("ls")
def list_policies(
    as_json: JsonOpt = False,
    status: Annotated[
        str | None, typer.Option(help="Only policies with this status (active, retired, checkpoint).")
    ] = None,
    category: Annotated[str | None, typer.Option(help="Only policies for faults of this category.")] = None,
    fault: Annotated[str | None, typer.Option(help="Only policies for this fault (any fault spec).")] = None,
) -> None:
    """List policies: id, name, fault, parent, status, created, size, mean return."""

    def action(store: LibraryStore) -> list[PolicyRecord]:
        fault_key = None
        if fault is not None:
            from library_store.fault_keys import canonical_fault

            canonical = canonical_fault(fault)
            fault_key = canonical.key if canonical else None
        return store.list_policies(fault_key=fault_key, category=category, status=status)

    records = _run(action)
    if as_json:
        _echo_json([record.to_dict() for record in records])
    else:
        typer.echo(_table([_row(record) for record in records]))


@app.command()
def show(policy_id: PolicyIdArg, as_json: JsonOpt = False) -> None:
    """Show everything recorded about one policy, and its lineage."""

    def action(store: LibraryStore) -> tuple[PolicyRecord, list[PolicyRecord]]:
        return store.get_policy(policy_id), store.lineage(policy_id)

    record, lineage = _run(action)
    fields = record.to_dict()
    fields["lineage"] = [ancestor.id for ancestor in lineage]
    if as_json:
        _echo_json(fields)
        return
    for name in sorted(fields):
        value = fields[name]
        text = json.dumps(value, sort_keys=True) if isinstance(value, dict | list) else str(value)
        typer.echo(f"{name:18} {text}")


@app.command()
def export(
    policy_id: PolicyIdArg,
    output: Annotated[Path, typer.Option("-o", "--output", help="Where to write the SB3 zip.")],
) -> None:
    """Write a policy's SB3 zip (checked against its sha256), which PPO.load opens."""
    content = _run(lambda store: store.load_artifact(policy_id))
    output.parent.mkdir(parents=True, exist_ok=True)
    output.write_bytes(content)
    typer.echo(f"policy {policy_id} written to {output} ({len(content)} bytes)")


@app.command("import")
def import_policy(
    path: Annotated[Path, typer.Argument(help="An SB3 PPO zip for FuelTanks-v0.")],
    fault: Annotated[str, typer.Option(help="The fault it was learned for: catalogue name, index, JSON.")],
    name: Annotated[str | None, typer.Option(help="Policy name (default: the file's stem).")] = None,
    parent: Annotated[int | None, typer.Option(help="Id of the policy it was derived from.")] = None,
) -> None:
    """Import an SB3 PPO zip; it is validated (SB3 PPO, FuelTanks-v0 spaces) before anything is written."""
    if not path.is_file():
        raise _fail(f"{path} is not a file")
    content = path.read_bytes()
    record = _run(
        lambda store: store.add_policy(content, name=name or path.stem, fault=fault, parent_id=parent)
    )
    typer.echo(
        f"imported {path} as policy {record.id} ({record.name} v{record.version}, {record.fault_name})"
    )


@app.command()
def retire(policy_id: PolicyIdArg) -> None:
    """Retire a policy: it is no longer a candidate, but stays in the library for lineage."""
    record = _run(lambda store: store.retire_policy(policy_id))
    typer.echo(f"policy {record.id} ({record.name} v{record.version}) retired")


try:
    from service.commands.distances import register as _register_distances
except ModuleNotFoundError as exc:  # written by another part of the project; absent until it lands
    if exc.name != "service.commands.distances":
        raise
else:
    _register_distances(app)
