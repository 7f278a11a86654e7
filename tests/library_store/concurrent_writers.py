"""A writer process for the concurrency test (importable, so that spawned processes can run it)."""

from __future__ import annotations

from typing import Any


def add_policies(url: str, content: bytes, name: str, count: int, start: Any, results: Any) -> None:
    """Open the library, wait for every writer to be ready, add ``count`` policies, report (id, version)."""
    import torch

    torch.set_num_threads(1)
    from library_store import LibraryStore

    store = LibraryStore.open(url)
    try:
        store.expected_spaces  # noqa: B018  (resolve once before the race, not inside it)
        start.wait()
        added = [store.add_policy(content, name=name, training={"writer": True}) for _ in range(count)]
        results.put([(record.id, record.version) for record in added])
    except BaseException as exc:
        results.put(repr(exc))
        raise
    finally:
        store.close()
