"""Concurrent writers: 50 policies added at once from several processes get 50 distinct versions."""

from __future__ import annotations

import io
import multiprocessing

import pytest

from library_store import LibraryStore
from tests.library_store.concurrent_writers import add_policies
from tests.library_store.policies import fuel_tanks_ppo

WRITERS = 4
POLICIES = 50


@pytest.mark.slow
def test_concurrent_adds_get_distinct_versions(store: LibraryStore, database_url: str) -> None:
    buffer = io.BytesIO()
    fuel_tanks_ppo(seed=5).save(buffer)
    content = buffer.getvalue()
    counts = [POLICIES // WRITERS + (1 if i < POLICIES % WRITERS else 0) for i in range(WRITERS)]
    context = multiprocessing.get_context("spawn")
    start = context.Barrier(WRITERS)
    results = context.Queue()
    writers = [
        context.Process(target=add_policies, args=(database_url, content, "concurrent", n, start, results))
        for n in counts
    ]
    for writer in writers:
        writer.start()
    reports = [results.get(timeout=300) for _ in writers]
    for writer in writers:
        writer.join(timeout=60)
    failures = [report for report in reports if isinstance(report, str)]
    assert not failures, failures
    added = [pair for report in reports for pair in report]

    assert len(added) == POLICIES
    assert len({policy_id for policy_id, _ in added}) == POLICIES
    versions = sorted(version for _, version in added)
    assert versions == list(range(1, POLICIES + 1))
    stored = store.list_policies(name="concurrent")
    assert sorted(p.version for p in stored) == versions
    for record in stored:
        assert store.load_policy(record.id) is not None
