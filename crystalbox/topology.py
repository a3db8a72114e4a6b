"""Generated networks: coupling matrices of standard topologies and seeded parameter draws.

Pure functions of their arguments (a seed, never global randomness); the configuration
calls them to turn ``{topology = "ring"}`` or ``{distribution = "normal", ...}`` into the
explicit tuples an :class:`~crystalbox.model.OscillatorNetwork` holds, so a generated
network and the same network written out by hand are the same problem (same hash).

Topologies (adjacency ``A``, no self-loops)
    ``global``        A_ij = 1 for all i ≠ j (all-to-all).
    ``ring``          A_ij = 1 for the ``neighbours`` nearest on each side (periodic).
    ``random``        Erdős–Rényi G(N, p): each unordered pair linked with probability p
                      (symmetric), drawn with ``numpy.random.default_rng(seed)``.
    ``hierarchical``  A_ij = ``inside`` when i, j are in the same cluster, ``between``
                      otherwise: clusters coupled strongly inside, weakly between.
Normalisation divides row i by N (``size``, the Kuramoto K/N convention that makes global
coupling a mean field) or by its degree Σ_j A_ij (``degree``). The ``diffusive`` form is
``A − diag(Σ_j A_ij)``, so that Σ_j M_ij ẋ_j = Σ_j A_ij (ẋ_j − ẋ_i): coupling that vanishes
when the oscillators agree, as the paper's ε = [[−1, 1], [1, −1]].
"""

from __future__ import annotations

import enum
from collections.abc import Sequence

import numpy as np


class Topology(enum.StrEnum):
    GLOBAL = "global"
    RING = "ring"
    RANDOM = "random"
    HIERARCHICAL = "hierarchical"


class CouplingForm(enum.StrEnum):
    DIFFUSIVE = "diffusive"
    ADJACENCY = "adjacency"


class Normalisation(enum.StrEnum):
    NONE = "none"
    SIZE = "size"
    DEGREE = "degree"


class Distribution(enum.StrEnum):
    NORMAL = "normal"
    UNIFORM = "uniform"


def adjacency(
    topology: Topology,
    size: int,
    *,
    neighbours: int = 1,
    probability: float = 0.0,
    seed: int = 0,
    clusters: Sequence[int] = (),
    inside: float = 1.0,
    between: float = 0.0,
) -> np.ndarray:
    """The weighted adjacency matrix (N × N, zero diagonal) of a topology.

    Raises
    ------
    ValueError
        On parameters the topology cannot use (a ring wider than the network, clusters
        that do not add up to N).
    """
    a = np.zeros((size, size))
    if topology is Topology.GLOBAL:
        a[:] = 1.0
    elif topology is Topology.RING:
        if not 1 <= neighbours <= (size - 1) // 2 and not (size == 2 and neighbours == 1):
            widest = max((size - 1) // 2, 1)
            raise ValueError(f"a ring of {size} has 1 to {widest} neighbours per side, got {neighbours}")
        for shift in range(1, neighbours + 1):
            i = np.arange(size)
            a[i, (i + shift) % size] = 1.0
            a[i, (i - shift) % size] = 1.0
    elif topology is Topology.RANDOM:
        if not 0.0 <= probability <= 1.0:
            raise ValueError(f"the link probability must be in [0, 1], got {probability}")
        rng = np.random.default_rng(seed)
        upper = np.triu(rng.random((size, size)) < probability, k=1)
        a = (upper | upper.T).astype(float)
    else:
        if not clusters or sum(clusters) != size:
            raise ValueError(f"hierarchical coupling needs cluster sizes that sum to N = {size}, got {tuple(clusters)}")
        label = np.repeat(np.arange(len(clusters)), clusters)
        a = np.where(label[:, None] == label[None, :], inside, between)
    np.fill_diagonal(a, 0.0)
    return a


def coupling_matrix(
    a: np.ndarray, *, form: CouplingForm = CouplingForm.DIFFUSIVE, normalisation: Normalisation = Normalisation.NONE
) -> tuple[tuple[float, ...], ...]:
    """The coupling matrix (as nested tuples) of an adjacency matrix ``a``."""
    m = np.array(a, dtype=float)
    if normalisation is Normalisation.SIZE:
        m /= len(m)
    elif normalisation is Normalisation.DEGREE:
        degree = m.sum(axis=1)
        m = np.divide(m, degree[:, None], out=np.zeros_like(m), where=degree[:, None] != 0)
    if form is CouplingForm.DIFFUSIVE:
        m -= np.diag(m.sum(axis=1))
    return tuple(tuple(float(v) for v in row) for row in m)


def draw(distribution: Distribution, size: int, *, seed: int, first: float, second: float) -> tuple[float, ...]:
    """``size`` seeded draws: normal(mean=first, std=second) or uniform[low=first, high=second)."""
    rng = np.random.default_rng(seed)
    if distribution is Distribution.NORMAL:
        values = rng.normal(first, second, size)
    else:
        values = rng.uniform(first, second, size)
    return tuple(float(v) for v in values)
