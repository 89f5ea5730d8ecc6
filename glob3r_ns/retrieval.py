"""Global image descriptors for retrieval: VLAD over the set's own RootSIFT (no download).

Used by the window planner (pseudo-order of unordered sets) and by loop association (similar
keyframes far apart in the sequence; paper supplement: cosine similarity above 0.5).

- Vocabulary: ``num_words`` k-means centres of a sample of the set's own local descriptors
  (seeded, so a run is reproducible). No learned model and no file is needed.
- VLAD (Jegou et al. 2010, with the intra-normalisation of Arandjelovic & Zisserman 2013):
  each local descriptor is assigned to its nearest word and the residuals to the word are
  summed per word; each word's sum is L2-normalised (intra-normalisation, so that bursty
  repeated texture does not dominate), the whole vector is L2-normalised.
- Centring: the set's mean VLAD vector is subtracted and the vectors re-normalised, so that
  what every image of the set shares (the same sky, the same floor texture) does not count as
  similarity. Unrelated views of the set then score near 0 and views of the same place high,
  which gives the paper's fixed threshold (0.5) a meaning independent of the vocabulary.

Shapes: local descriptors are (K_i, D) float32 unit vectors (RootSIFT, D = 128); global
descriptors are (N, num_words * D) float32 unit vectors (a row of zeros for an image without
features); similarities are (N, N) cosine values in [-1, 1].

``vlad`` is the vectorised path; ``vlad_reference`` the plain loop it is tested against.
``rootsift_features`` extracts descriptors on a small grey copy when no frontend features are
at hand (e.g. for a learned frontend).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import cv2
import numpy as np

__all__ = [
    "RetrievalConfig",
    "build_vocabulary",
    "calibrated_similarity",
    "global_descriptors",
    "rootsift_features",
    "similarity",
    "vlad",
    "vlad_reference",
]


@dataclass(frozen=True)
class RetrievalConfig:
    """Settings of the global descriptors."""

    num_words: int = 32
    """k-means vocabulary size (VLAD dimension = num_words * 128)."""
    features_per_image: int = 1000
    """Strongest local descriptors per image used for VLAD (the frontend orders them by
    response)."""
    train_descriptors: int = 40000
    """Largest sample of local descriptors the vocabulary is trained on."""
    kmeans_iterations: int = 15
    """Lloyd iterations of the vocabulary's k-means."""
    seed: int = 0
    """Seeds the training sample and the k-means initialisation."""
    centre: bool = True
    """Subtract the set's mean descriptor before the cosine (see the module docstring)."""


def rootsift_features(image: np.ndarray, max_side: int = 480, max_features: int = 1000) -> np.ndarray:
    """(K, 128) float32 RootSIFT descriptors of an (H, W, 3) uint8 RGB image, strongest first,
    extracted on a grey copy whose longer side is at most ``max_side``."""
    grey = cv2.cvtColor(image, cv2.COLOR_RGB2GRAY)
    h, w = grey.shape
    if max(h, w) > max_side:
        s = max_side / max(h, w)
        grey = cv2.resize(grey, (round(w * s), round(h * s)), interpolation=cv2.INTER_AREA)
    kps, desc = cv2.SIFT_create(nfeatures=max_features).detectAndCompute(grey, None)
    if desc is None or len(kps) == 0:
        return np.zeros((0, 128), np.float32)
    order = np.argsort([-k.response for k in kps], kind="stable")
    d = desc[order].astype(np.float32)
    d /= np.maximum(d.sum(1, keepdims=True), 1e-12)
    d = np.sqrt(d)
    return d / np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-12)


def _nearest(x: np.ndarray, centres: np.ndarray, block: int = 8192) -> np.ndarray:
    """(M,) index of the nearest centre (L2) of each row of ``x``, in row blocks."""
    c2 = np.sum(centres * centres, axis=1)
    out = np.empty(x.shape[0], dtype=np.int64)
    for r in range(0, x.shape[0], block):
        out[r : r + block] = np.argmin(c2[None, :] - 2.0 * (x[r : r + block] @ centres.T), axis=1)
    return out


def _word_sums(words: np.ndarray, x: np.ndarray, num_words: int) -> np.ndarray:
    """(num_words, D) sum of the rows of ``x`` (M, D) assigned to each word (``words`` (M,))."""
    order = np.argsort(words, kind="stable")
    starts = np.searchsorted(words[order], np.arange(num_words))
    sums = np.add.reduceat(x[order], np.minimum(starts, x.shape[0] - 1), axis=0)
    sums[np.bincount(words, minlength=num_words) == 0] = 0.0
    return sums.astype(np.float32)


def build_vocabulary(
    descriptors: Sequence[np.ndarray], config: RetrievalConfig = RetrievalConfig()
) -> np.ndarray:
    """(num_words, D) float32 k-means centres of a seeded sample of the local ``descriptors``
    (each (K_i, D)); random distinct descriptors as the start, ``kmeans_iterations`` Lloyd steps. Fewer words
    when the set has fewer distinct descriptors than ``num_words``."""
    # the sample of the concatenated descriptors, gathered image by image: ``descriptors`` may
    # load each image's array on demand (a long sequence's features are not all in memory)
    fpi = config.features_per_image
    sizes = np.array([min(np.shape(d)[0], fpi) for d in descriptors], dtype=np.int64)
    total = int(sizes.sum())
    if total == 0:
        raise ValueError("no local descriptors to build a vocabulary from (no image has features)")
    rng = np.random.default_rng(config.seed)
    if total > config.train_descriptors:
        pick = rng.choice(total, config.train_descriptors, replace=False)
    else:
        pick = np.arange(total)
    starts = np.concatenate([[0], np.cumsum(sizes)])
    order = np.argsort(pick, kind="stable")
    bounds = np.searchsorted(pick[order], starts)
    allx = None
    for i in np.flatnonzero(bounds[1:] > bounds[:-1]):
        rows = order[bounds[i] : bounds[i + 1]]  # sample positions drawn from image i
        x = np.asarray(descriptors[int(i)], np.float32)[:fpi]
        if allx is None:
            allx = np.empty((pick.shape[0], x.shape[1]), np.float32)
        allx[rows] = x[pick[rows] - starts[i]]
    k = min(config.num_words, allx.shape[0])
    # seeding: k distinct random descriptors (k-means++ costs k passes over the sample)
    C = allx[rng.choice(allx.shape[0], k, replace=False)].copy()
    for _ in range(config.kmeans_iterations):
        a = _nearest(allx, C)
        counts = np.bincount(a, minlength=k)
        sums = _word_sums(a, allx, k)
        moved = counts > 0
        C[moved] = sums[moved] / counts[moved, None]
    return C


def vlad(
    descriptors: Sequence[np.ndarray], vocabulary: np.ndarray, features_per_image: int | None = None
) -> np.ndarray:
    """(N, W * D) float32 intra-normalised, L2-normalised VLAD vectors (vectorised path).

    descriptors: N arrays (K_i, D) of local descriptors (the first ``features_per_image`` used).
    vocabulary: (W, D) word centres. An image without descriptors gets a row of zeros.
    """
    W, D = vocabulary.shape
    out = np.zeros((len(descriptors), W * D), dtype=np.float32)
    for n, d in enumerate(descriptors):
        x = np.asarray(d, np.float32)[:features_per_image]
        if x.shape[0] == 0:
            continue
        a = _nearest(x, vocabulary)
        v = _word_sums(a, x, W)
        v -= np.bincount(a, minlength=W)[:, None].astype(np.float32) * vocabulary  # sum of residuals
        v /= np.maximum(np.linalg.norm(v, axis=1, keepdims=True), 1e-12)
        v = v.ravel()
        out[n] = v / max(float(np.linalg.norm(v)), 1e-12)
    return out


def vlad_reference(
    descriptors: Sequence[np.ndarray], vocabulary: np.ndarray, features_per_image: int | None = None
) -> np.ndarray:
    """Plain reference of ``vlad``: one descriptor at a time, nearest word by explicit distances."""
    W, D = vocabulary.shape
    out = np.zeros((len(descriptors), W * D), dtype=np.float64)
    for n, d in enumerate(descriptors):
        x = np.asarray(d, np.float64)[:features_per_image]
        if x.shape[0] == 0:
            continue
        v = np.zeros((W, D))
        for row in x:
            w = int(np.argmin([np.sum((row - c) ** 2) for c in vocabulary.astype(np.float64)]))
            v[w] += row - vocabulary[w]
        for w in range(W):
            norm = np.linalg.norm(v[w])
            if norm > 1e-12:
                v[w] /= norm
        v = v.ravel()
        out[n] = v / max(float(np.linalg.norm(v)), 1e-12)
    return out


def global_descriptors(
    descriptors: Sequence[np.ndarray], config: RetrievalConfig = RetrievalConfig()
) -> np.ndarray:
    """(N, W * D) float32 unit global descriptors of N images from their local descriptors:
    a vocabulary built on these descriptors, VLAD, and (``config.centre``) the set's mean removed
    before re-normalising. Cosine similarity of two rows is their dot product (``similarity``)."""
    voc = build_vocabulary(descriptors, config)
    g = vlad(descriptors, voc, config.features_per_image)
    if config.centre and g.shape[0] > 1:
        has = np.linalg.norm(g, axis=1) > 0
        g[has] -= g[has].mean(0)
        g /= np.maximum(np.linalg.norm(g, axis=1, keepdims=True), 1e-12)
    return g


def similarity(descriptors: np.ndarray) -> np.ndarray:
    """(N, N) float64 cosine similarity of (N, E) unit global descriptors (rows of zeros score 0)."""
    g = np.asarray(descriptors, np.float64)
    return g @ g.T


def calibrated_similarity(similarity_matrix: np.ndarray, anchors: Sequence[tuple[int, int]]) -> np.ndarray:
    """(N, N) similarity divided by the median similarity of the ``anchors``: image pairs known
    to overlap (consecutive keyframes of a sequence, which the frontend verified).

    VLAD over a set's own small vocabulary is more viewpoint-sensitive than the paper's learned
    descriptor (two views a few degrees apart can score 0.3), so a fixed cosine threshold would
    mean different things on different sets; relative to the anchors, 1 means "as similar as
    neighbouring keyframes" and the paper's 0.5 "half as similar". Without anchors (or a
    non-positive median) the matrix is returned unchanged.
    """
    S = np.asarray(similarity_matrix, np.float64)
    if not len(anchors):
        return S
    a = np.asarray(anchors, dtype=np.int64)
    ref = float(np.median(S[a[:, 0], a[:, 1]]))
    return S / ref if ref > 1e-6 else S
