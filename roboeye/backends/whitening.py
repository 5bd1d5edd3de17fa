"""Learned whitening from labelled photos, shared by the 2D backends that offer it.

Radenovic et al. 2016, "CNN image retrieval learns from BoW": whiten by the covariance of
(photo - its item's catalog image) differences, then rotate by PCA, one affine map in all.

Legend: C catalog vectors, P photo vectors, D input dimension, M matching pairs.
"""

from __future__ import annotations

from collections.abc import Sequence

import faiss
import numpy as np


def unit_rows(x: np.ndarray) -> np.ndarray:
    """(N, D) -> (N, D) float32 rows of unit length (zero rows stay zero)."""
    return (x / np.maximum(np.linalg.norm(x, axis=1, keepdims=True), 1e-12)).astype(np.float32)


def pca_affine(vectors: np.ndarray, d_out: int) -> tuple[np.ndarray, np.ndarray]:
    """Plain PCA of (N, D) vectors to ``d_out`` dims as y = A x + b: A (d_out, D), b (d_out,)."""
    pca = faiss.PCAMatrix(vectors.shape[1], d_out, 0.0)
    pca.train(np.ascontiguousarray(vectors, np.float32))
    a = faiss.vector_to_array(pca.A).reshape(d_out, vectors.shape[1]).astype(np.float64)
    return a, faiss.vector_to_array(pca.b).astype(np.float64)


def training_pairs(
    catalog_items: Sequence[str], photo_items: Sequence[str], images: int, minimum: int
) -> np.ndarray:
    """(M, 2) = (photo row, catalog row) of every photo and catalog image of the same item.

    ``images`` is the number of catalog images (one item id each); ValueError when the ids do not
    cover them, when there are fewer than ``minimum`` photos, or a photo's item is not in the catalog.
    """
    if len(catalog_items) != images:
        raise ValueError(f"got {len(catalog_items)} item ids for {images} catalog images")
    if len(photo_items) < minimum:
        raise ValueError(
            f"learned whitening needs at least {minimum} training photos, "
            f"got {len(photo_items)}; give none to whiten by the catalog alone"
        )
    rows_of_item: dict[str, list[int]] = {}
    for row, item in enumerate(catalog_items):
        rows_of_item.setdefault(item, []).append(row)
    unknown = sorted(set(photo_items) - set(rows_of_item))
    if unknown:
        raise ValueError(f"training photos of items not in the catalog: {unknown[:5]}")
    return np.array([(p, row) for p, item in enumerate(photo_items) for row in rows_of_item[item]])


def learned_whitening(
    catalog: np.ndarray,
    photos: np.ndarray,
    pairs: np.ndarray,
    pre_dim: int,
    out_dim: int,
    ridge: float,
) -> faiss.LinearTransform:
    """The affine map y = A x + b of Radenovic et al.'s learned whitening.

    catalog (C, D) and photos (P, D) vectors; pairs (M, 2) = (photo row, catalog row) of the
    same item. Plain PCA of both to ``pre_dim``; whiten by the covariance of the pairs'
    differences (plus ``ridge`` x its mean eigenvalue); rotate by the PCA of the whitened
    vectors and keep ``out_dim`` directions.
    """
    both = np.concatenate([catalog, photos])
    d0 = min(pre_dim, len(both) - 1)
    a0, b0 = pca_affine(both, d0)
    pre_catalog, pre_photos = catalog @ a0.T + b0, photos @ a0.T + b0
    diff = pre_photos[pairs[:, 0]] - pre_catalog[pairs[:, 1]]
    match_cov = diff.T @ diff / len(diff)
    match_cov += ridge * np.trace(match_cov) / d0 * np.eye(d0)
    values, vectors = np.linalg.eigh(match_cov)
    whiten = vectors @ np.diag(np.maximum(values, 1e-12) ** -0.5) @ vectors.T  # (d0, d0), symmetric
    mean = pre_catalog.mean(axis=0)
    whitened = (np.concatenate([pre_catalog, pre_photos]) - mean) @ whiten.T
    values, vectors = np.linalg.eigh(whitened.T @ whitened / len(whitened))
    rotate = vectors[:, np.argsort(values)[::-1][: min(out_dim, d0)]].T  # (d, d0)
    a, b = rotate @ whiten @ a0, rotate @ whiten @ (b0 - mean)
    transform = faiss.LinearTransform(a.shape[1], a.shape[0], True)
    faiss.copy_array_to_vector(np.ascontiguousarray(a, np.float32).ravel(), transform.A)
    faiss.copy_array_to_vector(np.ascontiguousarray(b, np.float32), transform.b)
    transform.is_trained = True
    return transform
