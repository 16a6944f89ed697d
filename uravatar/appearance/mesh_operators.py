"""Sparse operators on the template mesh for the intrinsic decomposition
(``uravatar.appearance.intrinsic``): its edges, a weighted graph Laplacian, albedo-edge weights
and the barycentric interpolation matrix."""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp


def unique_edges(edges: np.ndarray) -> np.ndarray:
    """[E', 2] undirected edges without duplicates and self-loops, sorted."""
    e = np.unique(np.sort(np.asarray(edges), axis=1), axis=0)
    return e[e[:, 0] != e[:, 1]]


def mesh_laplacian(edges: np.ndarray, num_vertices: int, weights: np.ndarray | None = None) -> sp.csr_matrix:
    """[U, U] weighted graph Laplacian D − A of unique undirected ``edges [E, 2]``
    (``unique_edges``) with edge ``weights [E]`` (default 1)."""
    w = np.ones(len(edges)) if weights is None else np.asarray(weights, np.float64)
    rows = np.concatenate([edges[:, 0], edges[:, 1]])
    cols = np.concatenate([edges[:, 1], edges[:, 0]])
    adj = sp.coo_matrix((np.concatenate([w, w]), (rows, cols)), shape=(num_vertices, num_vertices)).tocsr()
    return (sp.diags(np.asarray(adj.sum(1)).ravel()) - adj).tocsr()


def edge_weights(albedo: np.ndarray, edges: np.ndarray, scale: float) -> np.ndarray:
    """[E] Welsch weights exp(−½ (Δ/σ)²) of edges from the log-albedo difference Δ across them.

    Welsch rather than Cauchy: a material border must decouple almost completely, or a strong
    smoothness prior still drags the light to hide it."""
    if not np.isfinite(scale):
        return np.ones(len(edges))
    log = np.log(np.maximum(albedo, 1e-4))
    diff = np.linalg.norm(log[edges[:, 0]] - log[edges[:, 1]], axis=1)
    return np.exp(-0.5 * (diff / scale) ** 2)


def interpolation_matrix(corners: np.ndarray, barycentrics: np.ndarray, num_vertices: int) -> sp.csr_matrix:
    """[N, U] sparse barycentric interpolation: (M @ values)[p] = Σ_k b_pk values[corner_pk]."""
    n = corners.shape[0]
    rows = np.repeat(np.arange(n), 3)
    return sp.csr_matrix((barycentrics.ravel(), (rows, corners.ravel())), shape=(n, num_vertices))
