"""Policy-library performance on SQLite and PostgreSQL: add, list and load policies.

For each database (a fresh SQLite file; a fresh PostgreSQL database created through the admin URL and
dropped afterwards) it prints:

* adds/s over ``--policies`` additions of an SB3 PPO model for FuelTanks-v0 (serialisation, validation,
  version allocation and the insert of metadata and artifact, one transaction each),
* the median time to list every policy (``--repeats`` repeats; no artifact is read),
* the median time to load ``--loads`` policies as PPO (sha256 and spaces checked).

This script asserts nothing.

Usage: ``python benchmarks/bench_library.py [--policies 1000] [--loads 10] [--repeats 5]
[--postgres-url postgresql+psycopg://postgres@127.0.0.1:5432/postgres] [--no-postgres]``
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time
import uuid
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import gymnasium as gym
import torch

from library_store import LibraryStore
from library_store.migrate import upgrade

SMALL_PPO = {"n_steps": 64, "batch_size": 32, "device": "cpu"}


def fuel_tanks_model(seed: int):  # noqa: ANN201
    """A PPO model (default MlpPolicy, untrained) on FuelTanks-v0."""
    from stable_baselines3 import PPO

    import simulator  # noqa: F401  (registers FuelTanks-v0)

    return PPO("MlpPolicy", gym.make("FuelTanks-v0"), seed=seed, **SMALL_PPO)


@contextmanager
def sqlite_database() -> Iterator[str]:
    with tempfile.TemporaryDirectory() as directory:
        yield f"sqlite:///{Path(directory) / 'library.db'}"


@contextmanager
def postgres_database(admin_url: str) -> Iterator[str]:
    import psycopg
    from psycopg import sql
    from sqlalchemy.engine import make_url

    admin = make_url(admin_url)
    name = f"ftc_bench_{uuid.uuid4().hex[:12]}"
    conninfo = admin.set(drivername="postgresql").render_as_string(hide_password=False)
    with psycopg.connect(conninfo, autocommit=True) as connection:
        connection.execute(sql.SQL("CREATE DATABASE {}").format(sql.Identifier(name)))
        try:
            yield admin.set(database=name).render_as_string(hide_password=False)
        finally:
            connection.execute(
                sql.SQL("DROP DATABASE IF EXISTS {} WITH (FORCE)").format(sql.Identifier(name))
            )


def bench(label: str, url: str, policies: int, loads: int, repeats: int) -> None:
    upgrade(url)
    store = LibraryStore.open(url)
    try:
        models = [fuel_tanks_model(seed) for seed in range(4)]
        faults = ["nominal", "leaks-1", "pumps-2", "valves25-1"]
        store.expected_spaces  # noqa: B018  (resolve FuelTanks-v0's spaces before timing)
        started = time.perf_counter()
        ids = []
        for i in range(policies):
            record = store.add_policy(
                models[i % 4],
                name=f"bench-{i % 50}",
                fault=faults[i % 4],
                training={"mean_return": -float(i)},
            )
            ids.append(record.id)
        add_seconds = time.perf_counter() - started

        list_times = []
        for _ in range(repeats):
            started = time.perf_counter()
            listed = store.list_policies()
            list_times.append(time.perf_counter() - started)
        filtered_times = []
        for _ in range(repeats):
            started = time.perf_counter()
            store.list_policies(category="leaks", status="active")
            filtered_times.append(time.perf_counter() - started)

        load_times = []
        step = max(1, len(ids) // loads)
        for policy_id in ids[::step][:loads]:
            started = time.perf_counter()
            store.load_policy(policy_id)
            load_times.append(time.perf_counter() - started)

        size = store.get_policy(ids[0]).size
        print(f"{label}:")
        print(
            f"  add     {policies} policies ({size / 1024:.0f} KiB each) in {add_seconds:.2f} s"
            f" = {policies / add_seconds:.1f} adds/s"
        )
        print(
            f"  list    {len(listed)} policies: median {statistics.median(list_times) * 1e3:.1f} ms"
            f" ({repeats} repeats); filtered by category+status: "
            f"{statistics.median(filtered_times) * 1e3:.1f} ms"
        )
        print(
            f"  load    {len(load_times)} policies as PPO: "
            f"median {statistics.median(load_times) * 1e3:.1f} ms"
            f" (min {min(load_times) * 1e3:.1f}, max {max(load_times) * 1e3:.1f})"
        )
    finally:
        store.close()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--policies", type=int, default=1000)
    parser.add_argument("--loads", type=int, default=10)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--postgres-url", default="postgresql+psycopg://postgres@127.0.0.1:5432/postgres")
    parser.add_argument("--no-postgres", action="store_true")
    args = parser.parse_args()
    torch.set_num_threads(1)

    with sqlite_database() as url:
        bench("SQLite (WAL, file)", url, args.policies, args.loads, args.repeats)
    if not args.no_postgres:
        with postgres_database(args.postgres_url) as url:
            bench("PostgreSQL (psycopg 3, loopback)", url, args.policies, args.loads, args.repeats)


if __name__ == "__main__":
    main()
