"""Landmark tracks: pairwise matches merged transitively into one variable per landmark.

Nodes are (agent, feature) pairs; every verified pairwise match is an undirected edge. The
connected components of this graph (union-find, computed by
``scipy.sparse.csgraph.connected_components``, so there is no Python loop over features)
are the landmarks: a landmark seen by three agents becomes one variable, not three pairwise
copies. A component that holds two features of the same agent is contradictory (one camera
cannot see one landmark twice in one map), so it is dropped whole; its features stay singly
observed.

Track numbering is deterministic: tracks are ordered by their smallest node, nodes by agent
index and then feature index.

Two implementations give identical tracks: the numpy/scipy reference above and a compiled
union-find (:func:`_tracks_kernel`, union by the smaller root, so every root is its
component's smallest node and the numbering falls out of one pass over the nodes in order).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components

from agent.alignment_jit import Backend, jit, use_kernels


@dataclass(frozen=True)
class PairMatches:
    """Verified matches of one edge: feature ``idx_a[k]`` of agent ``a`` is ``idx_b[k]`` of ``b``."""

    a: int
    b: int
    idx_a: np.ndarray
    idx_b: np.ndarray


@dataclass(frozen=True)
class Tracks:
    """Observations of multiply seen landmarks, grouped by track.

    ``obs_agent, obs_feature, obs_track (M,)``: one row per (agent, feature) in a track,
    sorted by track, then agent. ``track_start (K + 1,)``: observations of track k are rows
    ``track_start[k]:track_start[k+1]``. ``node_track``: per agent, ``(m_a,)`` track index of
    each feature or -1. ``n_conflicts``: components dropped for holding one agent twice.
    """

    obs_agent: np.ndarray
    obs_feature: np.ndarray
    obs_track: np.ndarray
    track_start: np.ndarray
    node_track: tuple[np.ndarray, ...]
    n_conflicts: int

    @property
    def n_tracks(self) -> int:
        return int(self.track_start.shape[0] - 1)

    @property
    def track_size(self) -> np.ndarray:
        return np.diff(self.track_start)


@jit()
def _find(parent, x):
    while parent[x] != x:
        parent[x] = parent[parent[x]]  # path halving
        x = parent[x]
    return x


@jit()
def _tracks_kernel(node_agent, rows, cols, node_track, obs_node, track_start):
    """Union-find tracks. Fills ``node_track (total,)``, ``obs_node`` (observations, track-major)
    and ``track_start``; returns ``(n_tracks, n_observations, n_conflicts)``."""
    total = node_agent.shape[0]
    parent = np.arange(total)
    for e in range(rows.shape[0]):
        ra, rb = _find(parent, rows[e]), _find(parent, cols[e])
        if ra < rb:
            parent[rb] = ra
        elif rb < ra:
            parent[ra] = rb
    size = np.zeros(total, np.int64)
    last_agent = np.full(total, -1, np.int64)
    conflict = np.zeros(total, np.bool_)
    root = np.empty(total, np.int64)
    for i in range(total):  # nodes in order: one agent's nodes are contiguous
        r = _find(parent, i)
        root[i] = r
        size[r] += 1
        if last_agent[r] == node_agent[i]:
            conflict[r] = True
        last_agent[r] = node_agent[i]
    new_id = np.full(total, -1, np.int64)
    n_tracks, n_conflicts = 0, 0
    for i in range(total):  # roots are each component's smallest node: numbered in order
        if root[i] == i and size[i] >= 2:
            if conflict[i]:
                n_conflicts += 1
            else:
                new_id[i] = n_tracks
                track_start[n_tracks + 1] = size[i]
                n_tracks += 1
    for k in range(n_tracks):
        track_start[k + 1] += track_start[k]
    fill = track_start[:n_tracks].copy()
    for i in range(total):
        k = new_id[root[i]]
        node_track[i] = k
        if k >= 0:
            obs_node[fill[k]] = i
            fill[k] += 1
    return n_tracks, track_start[n_tracks], n_conflicts


def build_tracks(
    feature_counts: Sequence[int], matches: Sequence[PairMatches], backend: Backend = Backend.COMPILED
) -> Tracks:
    """Merge pairwise matches into tracks.

    ``feature_counts[a]``: number of features of agent a (agents indexed 0..N-1);
    ``matches``: verified matches of each accepted edge. ``backend``: the compiled union-find
    or the scipy reference (identical results).
    """
    counts = np.asarray(feature_counts, dtype=np.int64)
    n_agents = counts.shape[0]
    offsets = np.concatenate([[0], np.cumsum(counts)])
    total = int(offsets[-1])
    node_agent = np.repeat(np.arange(n_agents), counts)
    rows = [offsets[m.a] + np.asarray(m.idx_a, dtype=np.int64) for m in matches]
    cols = [offsets[m.b] + np.asarray(m.idx_b, dtype=np.int64) for m in matches]
    rows = np.concatenate(rows) if rows else np.zeros(0, dtype=np.int64)
    cols = np.concatenate(cols) if cols else np.zeros(0, dtype=np.int64)
    if use_kernels(backend):
        node_track = np.empty(total, dtype=np.int64)
        obs_node = np.empty(total, dtype=np.int64)
        track_start = np.zeros(total // 2 + 2, dtype=np.int64)
        K, M, n_conflicts = _tracks_kernel(node_agent.astype(np.int64), rows, cols, node_track, obs_node,
                                           track_start)
        nodes = obs_node[:M]
        obs_agent = node_agent[nodes].astype(np.int64)
        return Tracks(obs_agent=obs_agent, obs_feature=(nodes - offsets[obs_agent]).astype(np.int64),
                      obs_track=node_track[nodes].copy(), track_start=track_start[: K + 1].copy(),
                      node_track=tuple(node_track[offsets[a] : offsets[a + 1]].copy() for a in range(n_agents)),
                      n_conflicts=int(n_conflicts))

    labels = np.arange(total)
    if rows.size:
        graph = coo_matrix((np.ones(rows.size, dtype=np.int8), (rows, cols)), shape=(total, total))
        _, labels = connected_components(graph, directed=False)
    n_comp = int(labels.max()) + 1 if total else 0
    size = np.bincount(labels, minlength=n_comp)
    # Distinct agents per component: fewer than its size means one agent appears twice.
    distinct = np.bincount(np.unique(labels * max(n_agents, 1) + node_agent) // max(n_agents, 1), minlength=n_comp)
    multi = size >= 2
    conflict = multi & (distinct < size)
    valid = multi & ~conflict

    first_node = np.full(n_comp, total, dtype=np.int64)
    np.minimum.at(first_node, labels, np.arange(total))
    valid_labels = np.flatnonzero(valid)
    valid_labels = valid_labels[np.argsort(first_node[valid_labels], kind="stable")]
    new_id = np.full(n_comp, -1, dtype=np.int64)
    new_id[valid_labels] = np.arange(valid_labels.size)
    node_track = new_id[labels] if total else np.zeros(0, dtype=np.int64)

    nodes = np.flatnonzero(node_track >= 0)
    order = np.lexsort((nodes, node_track[nodes]))
    nodes = nodes[order]
    obs_track = node_track[nodes]
    obs_agent = node_agent[nodes]
    obs_feature = nodes - offsets[obs_agent]
    track_start = np.concatenate([[0], np.cumsum(np.bincount(obs_track, minlength=valid_labels.size))])
    per_agent = tuple(node_track[offsets[a] : offsets[a + 1]].copy() for a in range(n_agents))
    return Tracks(
        obs_agent=obs_agent.astype(np.int64),
        obs_feature=obs_feature.astype(np.int64),
        obs_track=obs_track.astype(np.int64),
        track_start=track_start.astype(np.int64),
        node_track=per_agent,
        n_conflicts=int(np.count_nonzero(conflict)),
    )
