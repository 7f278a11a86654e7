"""The per-plant ring buffer the dashboard reads (control.telemetry_ring): bounded, paged, consistent."""

from __future__ import annotations

import threading

from service.control.telemetry_ring import TelemetryRing

PARTS = {"centre": 0.0, "activity": 0.5, "spread": 0.3, "level": 0.8, "deficit": 0.25}


def fill(ring: TelemetryRing, seqs: range, episode_length: int = 10) -> None:
    for seq in seqs:
        first = seq % episode_length == 0
        ring.record(
            seq, seq // episode_length, (0.5,) * 6, 0.01, [seq % 2] * 6, 7, "nominal",
            None if first else 1.0, None if first else PARTS, seq % episode_length == episode_length - 1,
        )


def test_the_ring_keeps_the_newest_steps_only() -> None:
    ring = TelemetryRing(capacity=16, episodes=3, marks=2)
    fill(ring, range(100))
    samples, last = ring.since()
    assert [s["seq"] for s in samples] == list(range(84, 100)) and last == 99
    assert ring.since(last) == ([], 99)
    assert [e["episode"] for e in ring.episodes()] == [7, 8, 9]
    for label in ("a", "b", "c"):
        ring.mark("mode", label)
    assert [m["label"] for m in ring.marks()] == ["b", "c"]
    assert ring.version == (100, 3, 10)


def test_episode_returns_and_fuel() -> None:
    ring = TelemetryRing()
    fill(ring, range(10))
    (episode,) = ring.episodes()
    assert episode["return"] == 9.0 and episode["rewarded_steps"] == 9 and episode["steps"] == 10
    assert abs(episode["supplied"] - 0.1) < 1e-12
    assert episode["mean_deficit"] == 0.25 and episode["complete"] and episode["policy_ids"] == [7]
    assert ring.current_episode() is None


def test_a_limited_read_is_evenly_spaced_and_ends_with_the_newest() -> None:
    ring = TelemetryRing(capacity=100)
    fill(ring, range(100))
    samples, last = ring.since(-1, limit=10)
    cursors = [s["cursor"] for s in samples]
    assert len(cursors) == 10 and cursors[-1] == 99 and last == 99
    assert len({b - a for a, b in zip(cursors, cursors[1:], strict=False)}) == 1


def test_reads_up_to_a_version_agree_whatever_was_written_since() -> None:
    ring = TelemetryRing()
    fill(ring, range(20))
    ring.mark("diagnosis", "leaks-1")
    version = ring.version
    fill(ring, range(20, 30))
    ring.mark("mode", "buffering")
    samples, last = ring.since(9, upto=version[0])
    assert [s["seq"] for s in samples] == list(range(10, 20)) and last == 19
    assert [m["label"] for m in ring.marks(before=version[1])] == ["leaks-1"]


def test_concurrent_readers_never_see_a_torn_sample() -> None:
    ring = TelemetryRing(capacity=64)
    stop = threading.Event()
    problems: list[str] = []

    def read() -> None:
        cursor = -1
        while not stop.is_set():
            samples, cursor_next = ring.since(cursor)
            for sample in samples:
                if sample["valves"] != [sample["seq"] % 2] * 6 or sample["cursor"] != sample["seq"]:
                    problems.append(repr(sample))
            cursor = cursor_next

    readers = [threading.Thread(target=read) for _ in range(3)]
    for reader in readers:
        reader.start()
    fill(ring, range(20_000))
    stop.set()
    for reader in readers:
        reader.join()
    assert problems == []
