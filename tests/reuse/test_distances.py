"""Policy distances: zero on self, symmetric, equal to hand-computed cases; matrix, MDS and figures."""

from __future__ import annotations

import math

import numpy as np
import pytest

from service.reuse.buffer import TransitionBuffer
from service.reuse.distances import (
    METRICS,
    VALVE_PATTERNS,
    distance_matrix,
    joint_log_probabilities,
    mds_embedding,
    normalise,
    plot_heatmap,
    plot_mds,
    policy_distance,
)
from tests.reuse import constant_policy, make_model


def _buffer(n: int = 30, seed: int = 0) -> TransitionBuffer:
    rng = np.random.default_rng(seed)
    levels = rng.random((n, 6))
    return TransitionBuffer.from_arrays(
        levels=levels, valves=rng.integers(0, 2, (n, 6)), rewards=np.ones(n), next_levels=levels,
        dones=np.zeros(n), log_probs=np.zeros(n),
    )


@pytest.mark.parametrize("metric", METRICS)
def test_every_distance_is_zero_on_self_and_symmetric(metric: str) -> None:
    models = [make_model(seed=s) for s in range(3)]
    matrix = distance_matrix(models, _buffer(), metric)
    np.testing.assert_allclose(np.diag(matrix), 0.0, atol=1e-7)
    np.testing.assert_allclose(matrix, matrix.T)
    assert (matrix[~np.eye(3, dtype=bool)] > 0).all()
    assert policy_distance(models[0], models[0], _buffer(), metric) == pytest.approx(0.0, abs=1e-7)


def test_joint_distribution_covers_64_patterns_and_sums_to_one() -> None:
    logits = np.random.default_rng(2).normal(size=(5, 6))
    joint = np.exp(joint_log_probabilities(logits))
    assert joint.shape == (5, 64) and len({tuple(p) for p in VALVE_PATTERNS}) == 64
    np.testing.assert_allclose(joint.sum(axis=1), 1.0)


def test_jsd_matches_hand_computation_when_policies_differ_in_one_valve() -> None:
    # identical except valve 0 (0.5 vs 0.9): the 64-pattern JSD reduces to that of two Bernoullis
    a = constant_policy([0.5, 0.2, 0.3, 0.4, 0.6, 0.7], value=0.0)
    b = constant_policy([0.9, 0.2, 0.3, 0.4, 0.6, 0.7], value=0.0)
    kl_a = 0.5 * math.log2(0.5 / 0.7) + 0.5 * math.log2(0.5 / 0.3)
    kl_b = 0.9 * math.log2(0.9 / 0.7) + 0.1 * math.log2(0.1 / 0.3)
    expected = math.sqrt(0.5 * kl_a + 0.5 * kl_b)
    assert policy_distance(a, b, _buffer(), "jsd") == pytest.approx(expected, rel=1e-5)


def test_vector_metrics_match_hand_computation() -> None:
    a = constant_policy([0.5] * 6, value=0.0)
    b = constant_policy([0.8, 0.5, 0.5, 0.5, 0.5, 0.5], value=0.0)
    valves = [[1, 0, 0, 0, 0, 0], [0, 0, 0, 0, 0, 0]]
    levels = np.full((2, 6), 0.9)
    buffer = TransitionBuffer.from_arrays(levels, valves, [1, 1], levels, [0, 0], [0, 0])
    u = np.array([1 / 64, 1 / 64])  # a: every pattern 1/64
    v = np.array([0.8 / 32, 0.2 / 32])  # b: valve 0 open 0.8, the other five 1/32
    euclidean = float(np.sqrt(((u - v) ** 2).sum()))
    assert policy_distance(a, b, buffer, "euclidean") == pytest.approx(euclidean, rel=1e-5)
    assert policy_distance(a, b, buffer, "l1") == pytest.approx(float(np.abs(u - v).sum()), rel=1e-5)
    cosine = 1 - (u @ v) / (np.linalg.norm(u) * np.linalg.norm(v))
    assert policy_distance(a, b, buffer, "cosine") == pytest.approx(float(cosine), rel=1e-4)
    # vector-js compares the normalised vectors (0.5, 0.5) and (0.8, 0.2)
    m = np.array([0.65, 0.35])
    js = 0.5 * (0.5 * math.log2(0.5 / m[0]) + 0.5 * math.log2(0.5 / m[1])) + 0.5 * (
        0.8 * math.log2(0.8 / m[0]) + 0.2 * math.log2(0.2 / m[1])
    )
    assert policy_distance(a, b, buffer, "vector-js") == pytest.approx(math.sqrt(js), rel=1e-5)


def test_unknown_metric_is_refused_with_the_known_ones_named() -> None:
    with pytest.raises(ValueError, match="cosine"):
        distance_matrix([make_model()], _buffer(), "manhattan")


def test_normalised_matrix_and_mds_reproduce_a_known_geometry(tmp_path) -> None:
    points = np.array([[0.0, 0.0], [3.0, 0.0], [0.0, 4.0], [3.0, 4.0]])
    matrix = np.linalg.norm(points[:, None] - points[None], axis=-1)
    scaled = normalise(matrix)
    assert scaled.max() == pytest.approx(1.0) and scaled.min() == 0.0
    coords = mds_embedding(matrix)
    recovered = np.linalg.norm(coords[:, None] - coords[None], axis=-1)
    np.testing.assert_allclose(recovered, matrix, atol=1e-9)
    names, categories = ["nominal", "a", "b", "c"], ["nominal", "leaks", "leaks", "pumps"]
    assert plot_heatmap(scaled, names, categories, tmp_path / "fig4.png").stat().st_size > 1000
    assert plot_mds(coords, names, categories, tmp_path / "fig5.png").stat().st_size > 1000


def test_ftc_library_distances_writes_figures_and_json(tmp_path, monkeypatch) -> None:
    import json

    from typer.testing import CliRunner

    from library_store import LibraryStore
    from library_store.migrate import upgrade
    from service.cli import _build, app

    url = f"sqlite:///{tmp_path / 'library.db'}"
    upgrade(url)
    with LibraryStore.open(url) as store:
        store.add_policy(make_model(seed=0), name="nominal", fault=0, seed=0)
        store.add_policy(make_model(seed=1), name="leaks-1", fault="leaks-1", seed=0)
        store.add_policy(make_model(seed=2), name="pumps-1", fault="pumps-1", seed=0)
    monkeypatch.setenv("FTC_DATABASE_URL", url)
    _build()
    result = CliRunner().invoke(app, [
        "library", "distances", "--metric", "all", "--steps", "60", "--json",
        "--heatmap", str(tmp_path / "fig4.png"), "--mds", str(tmp_path / "fig5.png"),
    ])
    assert result.exit_code == 0, result.output
    payload = json.loads(result.stdout[result.stdout.index("{"):])
    assert [p["category"] for p in payload["policies"]] == ["nominal", "leaks", "pumps"]
    for metric in METRICS:
        matrix = np.array(payload["metrics"][metric]["matrix"])
        np.testing.assert_allclose(matrix, matrix.T)
        assert matrix.max() == pytest.approx(1.0) and np.diag(matrix).max() == 0.0
        assert (tmp_path / f"fig4-{metric}.png").exists() and (tmp_path / f"fig5-{metric}.png").exists()
    bad = CliRunner().invoke(app, ["library", "distances", "--metric", "hamming"])
    assert bad.exit_code == 2
