import numpy as np
import pytest

from raymvs_cli.sfm.guided_matching import candidate_pairs, epipole, guided_matches

W, H = 1000, 800
K = np.array([[900.0, 0, 500], [0, 900, 400], [0, 0, 1]])


def _rotation(axis, degrees):
    axis = np.asarray(axis, float) / np.linalg.norm(axis)
    a = np.radians(degrees)
    x = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + np.sin(a) * x + (1 - np.cos(a)) * x @ x


def _fundamental(R, t):
    """F of camera 2 = [R | t] against camera 1 = [I | 0], both with K: x2^T F x1 = 0."""
    tx = np.array([[0, -t[2], t[1]], [t[2], 0, -t[0]], [-t[1], t[0], 0]])
    Kinv = np.linalg.inv(K)
    return Kinv.T @ tx @ R @ Kinv


CASES = {  # camera 2 relative to camera 1
    "epipole outside": (_rotation([0, 1, 0.2], 15), np.array([-1.0, 0.1, 0.2])),
    "epipole inside": (_rotation([1, 0, 0], 2), np.array([0.05, 0.02, 1.0])),
    "epipole at infinity": (np.eye(3), np.array([1.0, 0.0, 0.0])),
}


def _points(n, seed):
    return np.random.default_rng(seed).uniform([0, 0], [W, H], (n, 2))


def _dense_sampson(x1, x2, F):
    h1 = np.c_[x1, np.ones(len(x1))]
    h2 = np.c_[x2, np.ones(len(x2))]
    l2, l1 = h1 @ F.T, h2 @ F
    num = l2 @ h2.T
    den = (l2[:, :2] ** 2).sum(1)[:, None] + (l1[:, :2] ** 2).sum(1)[None]
    return num**2 / den


@pytest.mark.parametrize("case", list(CASES))
def test_candidates_are_exactly_the_pairs_within_the_sampson_tolerance(case):
    R, t = CASES[case]
    F = _fundamental(R, t)
    x1, x2 = _points(700, 1), _points(900, 2)
    want = set(zip(*np.nonzero(_dense_sampson(x1, x2, F) <= 4.0**2), strict=True))
    i1, i2 = candidate_pairs(x1, x2, "F", F, 4.0)
    got = list(zip(i1.tolist(), i2.tolist(), strict=True))
    assert len(got) == len(set(got))  # each pair once
    assert set(got) == {(int(a), int(b)) for a, b in want}
    assert len(want) > 700  # a real band: the test would notice a search that finds nothing
    e = epipole(F)
    assert np.allclose(e @ F, 0, atol=1e-9 * np.abs(F).max())  # e2^T F = 0


def test_candidates_under_a_homography_are_the_pairs_within_the_transfer_error():
    Hm = np.array([[1.05, 0.02, 30.0], [-0.03, 0.98, -12.0], [1e-5, 2e-5, 1.0]])
    x1, x2 = _points(600, 3), _points(800, 4)
    h = np.c_[x1, np.ones(len(x1))] @ Hm.T
    p = h[:, :2] / h[:, 2:]
    want = np.nonzero(((p[:, None] - x2[None]) ** 2).sum(-1) <= 3.0**2)
    i1, i2 = candidate_pairs(x1, x2, "H", Hm, 3.0)
    assert sorted(zip(i1.tolist(), i2.tolist(), strict=True)) == sorted(
        zip(want[0].tolist(), want[1].tolist(), strict=True)
    )
    assert len(i1) > 5
    with pytest.raises(ValueError, match="kind"):
        candidate_pairs(x1, x2, "E", Hm, 3.0)


def _dense_reference(x1, x2, d1, d2, F, max_error, max_ratio, max_distance):
    """COLMAP's rules on the full distance matrix: out of the band = never chosen."""
    n1 = d1 / np.linalg.norm(d1, axis=1, keepdims=True)
    n2 = d2 / np.linalg.norm(d2, axis=1, keepdims=True)
    dist = np.arccos(np.clip(n1 @ n2.T, -1, 1))
    dist[_dense_sampson(x1, x2, F) > max_error**2] = np.inf

    def one_way(m):
        order = np.argsort(m, axis=1)
        best = m[np.arange(len(m)), order[:, 0]]
        second = m[np.arange(len(m)), order[:, 1]]
        ok = (best <= max_distance) & (best < max_ratio * second)
        return np.where(ok, order[:, 0], -1)

    m12, m21 = one_way(dist), one_way(dist.T)
    rows = [i for i in range(len(x1)) if m12[i] >= 0 and m21[m12[i]] == i]
    return np.array([[i, m12[i]] for i in rows]).reshape(-1, 2)


def test_guided_matches_follow_the_ratio_test_and_the_cross_check():
    """The same matches as the rules applied to the full distance matrix, on descriptors
    made so that the rules decide: near-copies in and out of each band."""
    rng = np.random.default_rng(5)
    R, t = CASES["epipole outside"]
    F = _fundamental(R, t)
    x1, x2 = _points(300, 6), _points(400, 7)
    d1 = rng.integers(0, 120, (300, 128)).astype(np.uint8)
    d2 = rng.integers(0, 120, (400, 128)).astype(np.uint8)
    close = np.argwhere(_dense_sampson(x1, x2, F) <= 16)
    for i, j in close[rng.permutation(len(close))[:600]]:  # partial copies: all distances
        mix = rng.uniform(0.3, 1.0)
        d2[j] = np.clip(mix * d1[i] + (1 - mix) * d2[j] + rng.normal(0, 3, 128), 0, 255)
    got = guided_matches(x1, x2, d1, d2, "F", F, 4.0, 0.8, 0.7)
    want = _dense_reference(x1, x2, d1.astype(float), d2.astype(float), F, 4.0, 0.8, 0.7)
    assert got.tolist() == want.tolist()
    assert 20 < len(got) < 300  # both outcomes of the rules occur
    one_way = guided_matches(x1, x2, d1, d2, "F", F, 4.0, 0.8, 0.7, cross_check=False)
    assert len(one_way) >= len(got) and set(map(tuple, got.tolist())) <= set(
        map(tuple, one_way.tolist())
    )


def test_guidance_recovers_the_matches_a_repeated_texture_hides():
    """Every feature of image 2 has a twin (the same descriptor) elsewhere in the image: the
    plain ratio test rejects every match; inside the epipolar band the twin is out of reach,
    so guided matching finds the true correspondences, and only those."""
    rng = np.random.default_rng(8)
    R, t = CASES["epipole outside"]
    X = np.c_[rng.uniform(-1, 1, (400, 2)), rng.uniform(4, 6, 400)]
    x1h = X @ K.T
    x2h = (X @ R.T + t) @ K.T
    x1, x2 = x1h[:, :2] / x1h[:, 2:], x2h[:, :2] / x2h[:, 2:]
    desc = rng.integers(0, 255, (400, 128)).astype(np.uint8)
    noisy = np.clip(desc + rng.normal(0, 4, desc.shape), 0, 255).astype(np.uint8)
    twins = x2 + rng.choice([-1, 1], (400, 2)) * rng.uniform(80, 200, (400, 2))
    x2_all = np.concatenate([x2 + rng.normal(0, 0.5, x2.shape), twins])
    d2_all = np.concatenate([noisy, noisy])
    F = _fundamental(R, t)
    # no guidance (every pair a candidate): the twins defeat the ratio test
    n1 = desc / np.linalg.norm(desc.astype(float), axis=1, keepdims=True)
    n2 = d2_all / np.linalg.norm(d2_all.astype(float), axis=1, keepdims=True)
    dist = np.sort(np.arccos(np.clip(n1 @ n2.T, -1, 1)), axis=1)
    assert (dist[:, 0] < 0.8 * dist[:, 1]).mean() < 0.05
    found = guided_matches(x1, x2_all, desc, d2_all, "F", F)
    assert all(i == j for i, j in found.tolist())  # never a twin, never a wrong point
    # a twin that lands in the band ties with the true match (no match there); the others
    # leave the true match alone in its band
    twin_error = np.diag(_dense_sampson(x1, twins, F))
    assert len(found) >= 0.95 * np.sum(twin_error > 4.0**2) > 300


def test_guided_matches_of_nothing():
    F = _fundamental(*CASES["epipole outside"])
    empty = guided_matches(
        np.zeros((0, 2)), _points(5, 0), np.zeros((0, 128)), np.ones((5, 128)), "F", F
    )
    assert empty.shape == (0, 2)
    with pytest.raises(ValueError, match="descriptor"):
        guided_matches(_points(3, 0), _points(3, 1), np.ones((2, 128)), np.ones((3, 128)), "F", F)
