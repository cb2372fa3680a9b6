"""HAP step 3: grow subspaces with the modified Dijkstra (Sukkar et al. 2023; docs/hap.md).

A subspace is grown from a root pose, once for each valid IK solution of the root. When a
pose is popped from the queue, it is locked to the configuration it was reached with. Its
neighbours are then offered their IK solution nearest (L-inf) to that configuration, and
the offer is taken only when that distance is below epsilon and the interpolated joint
motion is collision-free (`graph.MotionChecker`). The edge cost is that L-inf distance.
The growth's cost is the sum of the path costs of the poses it reached plus c_max for every
pose it did not reach, which rewards coverage.

Several random roots are tried and the cheapest growth is kept: its poses form one
subspace. They are then removed, and the next subspace grows over the rest, up to
`max_subspaces`. Because neighbouring poses inside a subspace are locked to nearby
configurations, a short task-space move maps to a short joint-space move with no
reconfiguration.

Unlike the public Python version (docs/hap.md), the cheapest growth is the one kept, not the
last one tried. Poses at the same position with different orientations are joined like
any others, and an early full cover simply ends the decomposition.
"""
from __future__ import annotations

import heapq
from dataclasses import dataclass

import numpy as np

from .graph import MotionChecker


@dataclass
class Growth:
    root: int
    root_solution: int
    locked: np.ndarray  # (M,) bool
    q: np.ndarray  # (M, 6) locked configurations (NaN where not locked)
    solution: np.ndarray  # (M,) index of the IK solution locked, -1 if none
    parent: np.ndarray  # (M,) Dijkstra tree parent, -1 for the root and unlocked
    path_cost: np.ndarray  # (M,) joint-space cost from the root (inf where unreached)
    cost: float


def grow(checker: MotionChecker, available: np.ndarray, root: int, root_solution: int,
         c_max: float) -> Growth:
    m = len(available)
    dist = np.full(m, np.inf)
    q = np.full((m, 6), np.nan)
    sol = np.full(m, -1)
    parent = np.full(m, -1)
    locked = np.zeros(m, bool)
    dist[root] = 0.0
    q[root] = checker.ps.ik_q[root, root_solution]
    sol[root] = root_solution
    heap = [(0.0, root)]
    while heap:
        d, i = heapq.heappop(heap)
        if locked[i] or d > dist[i]:
            continue
        locked[i] = True
        nb, b, q_new, step, ok = checker.transitions(i, q[i], int(sol[i]))
        new_d = d + step
        better = ok & available[nb] & ~locked[nb] & (new_d < dist[nb])
        if better.any():
            idx = nb[better]
            dist[idx], q[idx], sol[idx], parent[idx] = new_d[better], q_new[better], b[better], i
            for j, dj in zip(idx.tolist(), new_d[better].tolist()):
                heapq.heappush(heap, (dj, j))
    q[~locked] = np.nan
    sol[~locked] = -1
    parent[~locked] = -1
    cost = float(dist[locked].sum() + c_max * (available.sum() - locked.sum()))
    return Growth(root, root_solution, locked, q, sol, parent, np.where(locked, dist, np.inf), cost)


def decompose(checker: MotionChecker, roots: int, max_subspaces: int, c_max: float,
              rng: np.random.Generator, on_growth=None) -> list[Growth]:
    """Subspaces in the order found (each the cheapest of its root trials)."""
    m = len(checker.ps.poses)
    available = np.ones(m, bool)
    subspaces = []
    for _ in range(max_subspaces):
        candidates = np.flatnonzero(available)
        if len(candidates) == 0:
            break
        best = None
        for r in rng.choice(candidates, size=min(roots, len(candidates)), replace=False):
            for a in np.flatnonzero(checker.ps.ik_valid[r]):
                g = grow(checker, available, int(r), int(a), c_max)
                if on_growth:
                    on_growth(g)
                if best is None or g.cost < best.cost:
                    best = g
        subspaces.append(best)
        available &= ~best.locked
    return subspaces
