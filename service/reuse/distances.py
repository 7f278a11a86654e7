"""Distances between library policies on a buffer of states (figures 4 and 5 of the paper).

Two families, both over the states of a :class:`TransitionBuffer`:

- ``jsd``: at each buffered state, the Jensen-Shannon divergence between the two policies' action
  distributions, computed **exactly over the 64 joint valve patterns** (each pattern's probability is
  the product of six Bernoulli probabilities), in bits (base 2, so it lies in [0, 1]); the distance is
  the square root of its mean over the states (the root-mean-square of the per-state JS distances,
  which is itself a metric).
- the authors' variant: each policy becomes the vector ``p = (pi(u_t | x_t))_t`` of the probabilities
  it gives the buffered valve patterns, and vectors are compared with scipy's ``jensenshannon``
  (base 2; scipy normalises both vectors to sum 1 first), ``cosine``, ``euclidean`` and ``l1``
  (cityblock) distances. Metric names: ``vector-js``, ``cosine``, ``euclidean``, ``l1``.

:func:`distance_matrix` gives the pairwise matrix over a library, :func:`normalise` scales it to
[0, 1] (divided by its largest entry), :func:`mds_embedding` a classical (Torgerson) two-dimensional
MDS of it, and :func:`plot_heatmap` / :func:`plot_mds` draw the figures with fault categories marked.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
from scipy.spatial import distance as scipy_distance
from torch.nn import functional as F

from service.reuse.buffer import TransitionBuffer
from service.reuse.scorers import PolicyStack
from service.vocabulary import DistanceMetric
from simulator.plant import VALVE_PATTERNS
from simulator.plotting import pyplot

VECTOR_METRICS = tuple(m.value for m in DistanceMetric if m is not DistanceMetric.JSD)
METRICS = tuple(m.value for m in DistanceMetric)


def joint_log_probabilities(logits: np.ndarray | torch.Tensor) -> np.ndarray:
    """log-probability of each of the 64 valve patterns from six Bernoulli logits: (..., 6) -> (..., 64)."""
    logits_t = torch.as_tensor(logits, dtype=torch.float64)
    patterns = torch.as_tensor(VALVE_PATTERNS)
    log_open = F.logsigmoid(logits_t)
    log_closed = F.logsigmoid(-logits_t)
    return (log_open @ patterns.T + log_closed @ (1.0 - patterns).T).numpy()


def jensen_shannon(p: np.ndarray, q: np.ndarray, axis: int = -1) -> np.ndarray:
    """Jensen-Shannon divergence in bits between distributions along ``axis`` (each already sums to 1)."""
    p = np.asarray(p, dtype=np.float64)
    q = np.asarray(q, dtype=np.float64)
    m = 0.5 * (p + q)
    with np.errstate(divide="ignore", invalid="ignore"):
        kl_pm = np.where(p > 0, p * (np.log2(p) - np.log2(m)), 0.0).sum(axis=axis)
        kl_qm = np.where(q > 0, q * (np.log2(q) - np.log2(m)), 0.0).sum(axis=axis)
    return np.clip(0.5 * kl_pm + 0.5 * kl_qm, 0.0, 1.0)


def _jsd_matrix(stack: PolicyStack, levels: np.ndarray) -> np.ndarray:
    joint = np.exp(joint_log_probabilities(stack.logits(levels)))  # (L, T, 64)
    n = len(stack)
    matrix = np.zeros((n, n))
    for i in range(n):
        divergence = jensen_shannon(joint[i][None], joint[i:], axis=-1).mean(axis=-1)  # (n - i,)
        matrix[i, i:] = np.sqrt(divergence)
        matrix[i:, i] = matrix[i, i:]
    np.fill_diagonal(matrix, 0.0)
    return matrix


def _vector_distance(metric: str, u: np.ndarray, v: np.ndarray) -> float:
    if metric == "vector-js":
        if not u.any() or not v.any():
            return 0.0 if not u.any() and not v.any() else 1.0
        return float(scipy_distance.jensenshannon(u, v, base=2.0))
    if metric == "cosine":
        return float(scipy_distance.cosine(u, v))
    if metric == "euclidean":
        return float(scipy_distance.euclidean(u, v))
    if metric == "l1":
        return float(scipy_distance.cityblock(u, v))
    raise ValueError(f"unknown metric {metric!r}; known metrics: {', '.join(METRICS)}")


def action_probability_vectors(policies: Sequence[Any], buffer: TransitionBuffer) -> np.ndarray:
    """The authors' policy vectors: each policy's probability of every buffered valve pattern, (L, T)."""
    stack = PolicyStack(policies)
    return np.exp(stack.action_log_probs(buffer.levels, buffer.valves))


def distance_matrix(policies: Sequence[Any], buffer: TransitionBuffer, metric: str = "jsd") -> np.ndarray:
    """Pairwise distances (L, L) between policies (SB3 PPO models or policies) on ``buffer``'s states.

    Symmetric with a zero diagonal; not normalised (see :func:`normalise`).
    """
    if metric not in METRICS:
        raise ValueError(f"unknown metric {metric!r}; known metrics: {', '.join(METRICS)}")
    if len(buffer) == 0:
        raise ValueError("the buffer is empty: no states to compare policies on")
    if metric == "jsd":
        return _jsd_matrix(PolicyStack(policies), buffer.levels)
    vectors = action_probability_vectors(policies, buffer)
    n = len(vectors)
    matrix = np.zeros((n, n))
    for i in range(n):
        for j in range(i + 1, n):
            matrix[i, j] = matrix[j, i] = _vector_distance(metric, vectors[i], vectors[j])
    return matrix


def policy_distance(policy_a: Any, policy_b: Any, buffer: TransitionBuffer, metric: str = "jsd") -> float:
    """Distance between two policies on ``buffer`` (see the module docstring for the metrics)."""
    return float(distance_matrix([policy_a, policy_b], buffer, metric)[0, 1])


def normalise(matrix: np.ndarray) -> np.ndarray:
    """Scale a distance matrix into [0, 1] by its largest entry (all zeros stay zeros)."""
    matrix = np.asarray(matrix, dtype=np.float64)
    largest = float(matrix.max()) if matrix.size else 0.0
    return matrix / largest if largest > 0 else np.zeros_like(matrix)


def mds_embedding(matrix: np.ndarray, dimensions: int = 2) -> np.ndarray:
    """Classical (Torgerson) MDS: points (L, dimensions) whose Euclidean distances approximate ``matrix``.

    Double-centre the squared distances, keep the top eigenvectors scaled by the square roots of their
    (non-negative) eigenvalues. Deterministic up to the sign of each axis, which is fixed so that the
    largest-magnitude coordinate of each axis is positive.
    """
    d2 = np.asarray(matrix, dtype=np.float64) ** 2
    n = d2.shape[0]
    centring = np.eye(n) - np.full((n, n), 1.0 / n)
    gram = -0.5 * centring @ d2 @ centring
    eigenvalues, eigenvectors = np.linalg.eigh(gram)
    order = np.argsort(eigenvalues)[::-1][:dimensions]
    coords = eigenvectors[:, order] * np.sqrt(np.clip(eigenvalues[order], 0.0, None))
    for k in range(coords.shape[1]):
        if coords[np.argmax(np.abs(coords[:, k])), k] < 0:
            coords[:, k] *= -1
    if coords.shape[1] < dimensions:
        coords = np.hstack([coords, np.zeros((n, dimensions - coords.shape[1]))])
    return coords


_CATEGORY_COLOURS = {
    "nominal": "black",
    "valves25": "tab:blue",
    "valves50": "tab:cyan",
    "leaks": "tab:red",
    "pumps": "tab:green",
}


def _colour(category: str | None) -> str:
    return _CATEGORY_COLOURS.get(category or "nominal", "tab:purple")


def plot_heatmap(matrix: np.ndarray, names: Sequence[str], categories: Sequence[str | None], path: Path,
                 title: str = "Policy distances") -> Path:
    """Heat map of a (normalised) distance matrix with tick labels coloured by fault category."""
    plt = pyplot()

    fig, ax = plt.subplots(figsize=(8, 7))
    image = ax.imshow(matrix, cmap="viridis", vmin=0.0, vmax=max(1.0, float(np.max(matrix))))
    ax.set_xticks(range(len(names)), labels=list(names), rotation=90, fontsize=8)
    ax.set_yticks(range(len(names)), labels=list(names), fontsize=8)
    for ticks in (ax.get_xticklabels(), ax.get_yticklabels()):
        for label, category in zip(ticks, categories, strict=True):
            label.set_color(_colour(category))
    fig.colorbar(image, ax=ax, label="normalised distance")
    ax.set_title(title)
    return _save_figure(fig, path)


def _save_figure(fig, path: Path) -> Path:
    """Lay out, write (creating the folder) and close a figure; return where it went."""
    plt = pyplot()
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def plot_mds(coords: np.ndarray, names: Sequence[str], categories: Sequence[str | None], path: Path,
             title: str = "MDS of policy distances") -> Path:
    """Two-dimensional MDS scatter, one colour per fault category, each point labelled."""
    plt = pyplot()

    fig, ax = plt.subplots(figsize=(7, 6))
    seen: set[str] = set()
    for (x, y), name, category in zip(coords, names, categories, strict=True):
        label = category or "nominal"
        ax.scatter([x], [y], color=_colour(category), s=60, label=None if label in seen else label)
        seen.add(label)
        ax.annotate(name, (x, y), textcoords="offset points", xytext=(4, 4), fontsize=7)
    ax.legend(title="fault category")
    ax.set_xlabel("MDS 1")
    ax.set_ylabel("MDS 2")
    ax.set_title(title)
    return _save_figure(fig, path)
