"""Pair selection by image retrieval (raymvs_cli.sfm.retrieval) and its use in SfM."""

import json

import numpy as np
import pycolmap
import pytest
from _pipeline_helpers import synthetic_photos, umeyama

from raymvs_cli import sfm
from raymvs_cli.config import SfMConfig
from raymvs_cli.sfm import retrieval
from raymvs_cli.sfm.matching import pairing


def test_tfidf_hand_computed():
    # photo 0: words 0, 0, 1; photo 1: words 1, 2; photo 2: word 0. idf = log(1 + N / n_w)
    v = retrieval.tfidf_vectors([np.array([0, 0, 1]), np.array([1, 2]), np.array([0])], 3)
    idf = np.log([1 + 3 / 2, 1 + 3 / 2, 1 + 3 / 1])
    rows = np.sqrt(np.array([[2 / 3, 1 / 3, 0], [0, 1 / 2, 1 / 2], [1, 0, 0]]) * idf)
    np.testing.assert_allclose(v, rows / np.linalg.norm(rows, axis=1, keepdims=True), rtol=1e-6)
    # a word in every photo still counts (with 2 photos log(N / n) would zero photo 1)
    v = retrieval.tfidf_vectors([np.array([0, 1]), np.array([1])], 2)
    np.testing.assert_allclose(v[1], [0, 1], atol=1e-7)
    assert 0 < v[0, 1] < v[0, 0]  # the common word weighs less
    assert not retrieval.tfidf_vectors([np.array([], np.int64), np.array([1])], 2)[0].any()


def test_select_pairs_on_a_ring():
    n = 10
    angle = 2 * np.pi * np.arange(n) / n
    similarity = np.cos(angle[:, None] - angle[None])  # nearest on the ring = most similar
    ring = sorted((min(i, (i + 1) % n), max(i, (i + 1) % n)) for i in range(n))
    assert retrieval.select_pairs(similarity, 2) == ring  # each view's 2 neighbours: 10 pairs
    both = retrieval.select_pairs(similarity, 2, sequential=2)
    assert len(both) == 10 + 8  # plus (i, i + 2) for i = 0..7
    assert set(ring) < set(both) and (0, 2) in both and (7, 9) in both
    everything = retrieval.select_pairs(similarity, 50)
    assert len(everything) == n * (n - 1) // 2


def test_kmeans_recovers_separated_clusters():
    rng = np.random.default_rng(0)
    true = rng.normal(size=(8, 16)).astype(np.float32) * 5
    x = np.concatenate([c + rng.normal(size=(50, 16)).astype(np.float32) for c in true])
    centres = retrieval.kmeans(x, 8, seed=1)
    # converged on separated clusters: the centres are exactly the clusters' sample means
    means = x.reshape(8, 50, 16).mean(1)
    d = np.sqrt(((centres[:, None] - means[None]) ** 2).sum(-1))
    assert d.min(0).max() < 1e-4 and len(set(d.argmin(0))) == 8
    labels = retrieval.assign_words(x, centres)
    assert all(len(set(labels[50 * k : 50 * (k + 1)])) == 1 for k in range(8))
    np.testing.assert_array_equal(centres, retrieval.kmeans(x, 8, seed=1))  # deterministic


def _ring_photos(n_photos: int = 20, seed: int = 0) -> list[np.ndarray]:
    """SIFT-like descriptors of photos on a ring of 3 * n_photos landmarks: photo i sees
    the landmarks within +-4 of 3 i (neighbouring photos share 6 of their 9) and clutter."""
    rng = np.random.default_rng(seed)
    n_land = 3 * n_photos
    prototypes = rng.random((n_land, 128)).astype(np.float32)
    photos = []
    for i in range(n_photos):
        seen = [(3 * i + d) % n_land for d in range(-4, 5)]
        views = [prototypes[k] + 0.05 * rng.normal(size=(30, 128)) for k in seen]
        clutter = rng.random((100, 128))
        photos.append((np.clip(np.concatenate(views + [clutter]), 0, None) * 255).astype(np.uint8))
    return photos


def test_retrieval_picks_the_true_neighbours_of_a_ring():
    photos = _ring_photos()
    n = len(photos)
    order = np.random.default_rng(1).permutation(n)  # names not in ring order
    shuffled = [photos[k] for k in order]
    pairs, similarity = retrieval.retrieval_pairs(
        n, lambda i: shuffled[i], num_neighbors=2, sequential=0, num_words=128
    )
    ring_of = {i: int(k) for i, k in enumerate(order)}  # shuffled index -> ring position
    found = sorted(tuple(sorted((ring_of[a], ring_of[b]))) for a, b in pairs)
    ring = sorted((min(i, (i + 1) % n), max(i, (i + 1) % n)) for i in range(n))
    assert found == ring  # exactly the ring's edges: each photo's 2 most similar are neighbours
    assert similarity.shape == (n, n)
    np.testing.assert_allclose(np.diag(similarity), 1, rtol=1e-5)
    # a fixed seed gives the same pairs
    again, _ = retrieval.retrieval_pairs(
        n, lambda i: shuffled[i], num_neighbors=2, sequential=0, num_words=128
    )
    assert again == pairs
    # sequential neighbours in name order come on top
    with_seq, _ = retrieval.retrieval_pairs(
        n, lambda i: shuffled[i], num_neighbors=2, sequential=1, num_words=128
    )
    assert set(pairs) <= set(with_seq) and {(i, i + 1) for i in range(n - 1)} <= set(with_seq)


def test_pairing_resolution():
    names = [f"{i:03d}.jpg" for i in range(40)]
    auto = SfMConfig(retrieval_min_images=31)
    assert pairing(auto, names[:30]) == "exhaustive"
    assert pairing(auto, names[:31]) == "retrieval"
    assert pairing(SfMConfig(), names) == "exhaustive"  # the default: retrieval from 60
    assert pairing(auto.with_overrides(exhaustive_max_images=0), names) == "sequential"
    assert pairing(auto.with_overrides(pairing="exhaustive"), names) == "exhaustive"
    assert pairing(auto.with_overrides(pairing="retrieval"), names[:5]) == "retrieval"
    # COLMAP's pair list splits at spaces: such names fall back to unordered matching
    assert pairing(auto, names[:39] + ["my photo.jpg"]) == "exhaustive"
    with pytest.raises(ValueError, match="pairing must be one of"):
        SfMConfig(pairing="vocab")
    with pytest.raises(ValueError, match="global_ba_growth must be > 1"):
        SfMConfig(global_ba_growth=1.0)


@pytest.mark.slow
def test_sfm_with_retrieval_pairs_registers_all(tmp_path):
    """8 photos on an arc matched by retrieval alone (2 neighbours each, no sequential
    pairs): only listed pairs are matched, every view registers at the GT cameras, and a
    changed retrieval option matches again (no stale pairs)."""
    images, gt_views = synthetic_photos()
    config = SfMConfig(
        num_threads=1,
        guided_matching=False,
        pairing="retrieval",
        retrieval_neighbors=2,
        retrieval_sequential=0,
    )
    result = sfm.run_sfm(images, tmp_path / "work", config)
    assert len(result.views) == len(gt_views) and result.unregistered == []
    gt = np.stack([v.center for v in gt_views])
    est = np.stack([v.center for v in result.views])
    s, R, t = umeyama(est, gt)
    extent = np.linalg.norm(gt - gt.mean(0), axis=1).mean()
    assert np.linalg.norm(s * est @ R.T + t - gt, axis=1).max() < 0.02 * extent
    sfm_dir = tmp_path / "work" / "sfm"
    listed = {
        tuple(line.split())
        for line in (sfm_dir / "match_pairs.txt").read_text().split("\n")
        if line
    }
    assert len(gt_views) - 1 <= len(listed) <= 2 * len(gt_views)  # of 28: each view 2 others
    db = pycolmap.Database.open(str(sfm_dir / "database.db"))
    try:
        name_of = {img.image_id: img.name for img in db.read_all_images()}
        pair_ids, _ = db.read_two_view_geometry_num_inliers()
    finally:
        db.close()
    matched = {
        tuple(sorted(name_of[i] for i in pycolmap.pair_id_to_image_pair(p))) for p in pair_ids
    }
    assert matched == {tuple(sorted(p)) for p in listed}  # exactly the listed pairs
    assert json.loads((sfm_dir / "matches.done").read_text())["pairing"] == "retrieval"
    # neighbours on the arc: most listed pairs are adjacent views
    index = {f"{v.name}.png": i for i, v in enumerate(gt_views)}
    assert sum(abs(index[a] - index[b]) == 1 for a, b in listed) >= len(gt_views) - 2
    again = sfm.run_sfm(images, tmp_path / "work", config.with_overrides(retrieval_neighbors=3))
    relisted = (sfm_dir / "match_pairs.txt").read_text().split("\n")
    assert len([x for x in relisted if x]) > len(listed) and len(again.views) == len(gt_views)
