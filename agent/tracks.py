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
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components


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


def build_tracks(feature_counts: Sequence[int], matches: Sequence[PairMatches]) -> Tracks:
    """Merge pairwise matches into tracks.

    ``feature_counts[a]``: number of features of agent a (agents indexed 0..N-1);
    ``matches``: verified matches of each accepted edge.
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
