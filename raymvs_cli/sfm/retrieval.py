"""Image retrieval for SfM pair selection: which photos to match with which, without downloads.

A global descriptor per photo is built from the photo set's own SIFT descriptors (a
bag-of-visual-words, Sivic & Zisserman, ICCV 2003), so that each photo is matched only with its
most similar others instead of all of them. Steps of :func:`retrieval_pairs`:

1. Vocabulary: k-means (k-means++ seeds, then Lloyd's iterations) over a random sample of
   the photos' descriptors, each descriptor L2-normalised first.
2. Words: every descriptor of a photo is assigned to its nearest visual word (squared Euclidean
   distance, computed as ``|c|^2 - 2 x.c`` in chunks).
3. Global descriptors: per photo the word histogram as tf-idf (``tf = count / total``,
   ``idf = log(1 + N / photos containing the word)``: the smoothed form, as with few photos
   every word can be in all of them and ``log(N / n)`` would zero every vector), square-rooted
   against burstiness (Jegou et al., CVPR 2009: a repeated texture should not dominate),
   L2-normalised; the similarity of two photos is the cosine (dot product) of their vectors.
4. Pairs: each photo with its ``num_neighbors`` most similar others and its ``sequential``
   next photos in name order (robust where retrieval is weak: a capture is usually taken in
   order), symmetric, each pair once as ``(i, j)`` with ``i < j``.

Pure numpy: descriptors in, index pairs out (:mod:`raymvs_cli.sfm.matching` reads the database
and feeds COLMAP).
Deterministic for a seed.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import numpy as np

_CHUNK = 4096  # descriptors per distance block (4096 x K floats)


def normalise_descriptors(descriptors: np.ndarray) -> np.ndarray:
    """(n, D) descriptors (any dtype) -> float32 rows of unit L2 norm (zero rows stay zero)."""
    x = np.asarray(descriptors, dtype=np.float32)
    if x.ndim != 2:
        raise ValueError(f"descriptors must be (n, D), got shape {x.shape}")
    norm = np.linalg.norm(x, axis=1, keepdims=True)
    return x / np.maximum(norm, 1e-12)


def assign_words(descriptors: np.ndarray, vocabulary: np.ndarray) -> np.ndarray:
    """Nearest word of each descriptor.

    Args:
        descriptors: (n, D) float32.
        vocabulary: (K, D) float32 word centres.
    Returns:
        (n,) int64 word indices (ties: the lowest index).
    """
    n, dim = descriptors.shape
    num_words, dim_v = vocabulary.shape
    if dim != dim_v:
        raise ValueError(f"descriptors have {dim} dimensions, the vocabulary {dim_v}")
    half_sq = 0.5 * np.einsum("kd,kd->k", vocabulary, vocabulary)
    out = np.empty(n, dtype=np.int64)
    for s in range(0, n, _CHUNK):
        block = descriptors[s : s + _CHUNK]
        out[s : s + len(block)] = np.argmin(half_sq[None] - block @ vocabulary.T, axis=1)
    return out


def kmeanspp_seeds(samples: np.ndarray, num_centres: int, seed: int = 0) -> np.ndarray:
    """k-means++ seeding (Arthur & Vassilvitskii, 2007) on a random subset of at most
    ``20 * num_centres`` samples: each next centre is drawn with probability proportional to
    its squared distance to the nearest centre so far.

    Args:
        samples: (M, D) float32, M >= num_centres.
    Returns:
        (num_centres, D) float32, distinct samples.
    """
    rng = np.random.default_rng(seed)
    m = len(samples)
    pool = samples
    if m > 20 * num_centres:
        pool = samples[np.sort(rng.choice(m, size=20 * num_centres, replace=False))]
    chosen = [int(rng.integers(len(pool)))]
    d2 = np.einsum("md,md->m", pool - pool[chosen[0]], pool - pool[chosen[0]]).astype(np.float64)
    for _ in range(1, num_centres):
        total = d2.sum()
        if total <= 0:  # fewer distinct samples than centres: any unused sample
            free = np.setdiff1d(np.arange(len(pool)), chosen)
            nxt = int(free[0])
        else:
            nxt = int(np.searchsorted(np.cumsum(d2), rng.random() * total, side="right"))
            nxt = min(nxt, len(pool) - 1)
        chosen.append(nxt)
        diff = pool - pool[nxt]
        d2 = np.minimum(d2, np.einsum("md,md->m", diff, diff))
    return pool[chosen].copy()


def kmeans(samples: np.ndarray, num_words: int, iterations: int = 10, seed: int = 0) -> np.ndarray:
    """Lloyd's k-means from k-means++ seeds (:func:`kmeanspp_seeds`).

    An empty cluster is re-seeded at the sample farthest from its centre. Deterministic for a
    seed.

    Args:
        samples: (M, D) float32, M >= num_words.
        num_words: K, the number of centres.
        iterations: Lloyd iterations (assign, then move each centre to its samples' mean).
    Returns:
        (K, D) float32 centres.
    """
    m = len(samples)
    if not 1 <= num_words <= m:
        raise ValueError(f"kmeans: need 1 <= num_words <= samples, got {num_words} of {m}")
    centres = kmeanspp_seeds(samples, num_words, seed)
    for _ in range(iterations):
        labels = assign_words(samples, centres)
        counts = np.bincount(labels, minlength=num_words)
        order = np.argsort(labels, kind="stable")
        starts = np.concatenate([[0], np.cumsum(counts)[:-1]])[counts > 0]
        sums = np.add.reduceat(samples[order].astype(np.float64), starts, axis=0)
        centres[counts > 0] = (sums / counts[counts > 0, None]).astype(np.float32)
        empty = np.flatnonzero(counts == 0)
        if len(empty):
            dist = np.einsum("md,md->m", samples - centres[labels], samples - centres[labels])
            centres[empty] = samples[np.argsort(-dist, kind="stable")[: len(empty)]]
    return centres


def tfidf_vectors(words: Sequence[np.ndarray], num_words: int) -> np.ndarray:
    """Global descriptors of photos from their visual words (module step 3).

    Args:
        words: per photo, the (n_i,) word indices of its descriptors.
        num_words: K.
    Returns:
        (N, K) float32, rows of unit L2 norm (a photo without descriptors: a zero row).
    """
    counts = np.stack([np.bincount(w, minlength=num_words) for w in words]).astype(np.float64)
    n_photos = len(words)
    containing = (counts > 0).sum(0)
    idf = np.log1p(n_photos / np.maximum(containing, 1))  # never 0: see the module docstring
    tf = counts / np.maximum(counts.sum(1, keepdims=True), 1)
    v = np.sqrt(tf * idf[None])
    v /= np.maximum(np.linalg.norm(v, axis=1, keepdims=True), 1e-12)
    return v.astype(np.float32)


def select_pairs(
    similarity: np.ndarray, num_neighbors: int, sequential: int = 0
) -> list[tuple[int, int]]:
    """Pairs to match from a photo-to-photo similarity (module step 4).

    Args:
        similarity: (N, N), higher = more alike (the diagonal is ignored).
        num_neighbors: each photo's most similar others to keep (ties: the lower index).
        sequential: each photo is also paired with its next ``sequential`` photos by index.
    Returns:
        sorted unique ``(i, j)`` with ``i < j``.
    """
    n = len(similarity)
    if similarity.shape != (n, n):
        raise ValueError(f"similarity must be square, got shape {similarity.shape}")
    pairs: set[tuple[int, int]] = set()
    k = min(max(num_neighbors, 0), n - 1)
    if k > 0:
        s = np.asarray(similarity, dtype=np.float64).copy()
        np.fill_diagonal(s, -np.inf)
        order = np.argsort(-s, axis=1, kind="stable")[:, :k]
        for i in range(n):
            pairs.update((min(i, int(j)), max(i, int(j))) for j in order[i])
    for i in range(n):
        pairs.update((i, j) for j in range(i + 1, min(n, i + 1 + max(sequential, 0))))
    return sorted(pairs)


def retrieval_pairs(
    num_photos: int,
    descriptors: Callable[[int], np.ndarray],
    num_neighbors: int,
    sequential: int = 0,
    num_words: int = 1024,
    max_samples: int = 50_000,
    max_features: int = 4096,
    seed: int = 0,
) -> tuple[list[tuple[int, int]], np.ndarray]:
    """Pairs of photos to match, chosen by bag-of-words retrieval (module steps 1-4).

    Args:
        num_photos: N; photos are indexed 0..N-1 (in name order, for ``sequential``).
        descriptors: ``descriptors(i)`` -> (n_i, D) descriptors of photo i (called twice per
            photo, so that all of them need not be in memory at once).
        num_neighbors: most similar photos kept per photo.
        sequential: next photos in index order also kept per photo.
        num_words: vocabulary size K (fewer when there are under 20 samples per word).
        max_samples: descriptors sampled (evenly over the photos) to build the vocabulary.
        max_features: descriptors per photo used for its global descriptor (a random subset
            of larger sets).
        seed: seed of the sampling and of k-means.
    Returns:
        (pairs, similarity): sorted unique ``(i, j)``, ``i < j``; (N, N) float32 cosine
        similarities of the photos' global descriptors.
    """
    if num_photos < 2:
        return [], np.ones((num_photos, num_photos), np.float32)
    rng = np.random.default_rng(seed)
    per_photo = max(1, max_samples // num_photos)
    subsets: list[np.ndarray] = []
    samples = []
    for i in range(num_photos):
        x = normalise_descriptors(descriptors(i))
        keep = np.arange(len(x))
        if len(x) > max_features:
            keep = np.sort(rng.choice(len(x), size=max_features, replace=False))
        subsets.append(keep)
        pick = keep if len(keep) <= per_photo else rng.choice(keep, size=per_photo, replace=False)
        samples.append(x[np.sort(pick)])
    sample = np.concatenate(samples)
    k = int(min(num_words, max(1, len(sample) // 20)))
    vocabulary = kmeans(sample, k, iterations=8, seed=seed)
    words = [
        assign_words(normalise_descriptors(descriptors(i))[subsets[i]], vocabulary)
        for i in range(num_photos)
    ]
    vectors = tfidf_vectors(words, k)
    similarity = vectors @ vectors.T
    return select_pairs(similarity, num_neighbors, sequential), similarity
