"""The NumPy neighbour searches, components and assignment give SciPy's answers, and pull no SciPy in."""

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from scipy.optimize import linear_sum_assignment as scipy_lsa
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components as scipy_components
from scipy.spatial import cKDTree

from services.perception.neighbours import connected_components, knn_distances, linear_sum_assignment, pairs_within


def sonar_like(rng: np.random.Generator, n: int) -> np.ndarray:
    """Echoes on a few arcs of different density in a ~60 x 60 x 3 m volume, sparse outliers, some duplicates."""
    n_out = max(1, n // 30)
    per_arc = np.diff(np.linspace(0, n - n_out, 5).astype(int))
    arcs = []
    for m in per_arc:
        c, r = rng.uniform(-25, 25, 2), rng.uniform(2, 8)
        phi = rng.uniform(0, 2 * np.pi) + rng.uniform(0, 1.5, m)
        arc = np.stack([c[0] + r * np.cos(phi), c[1] + r * np.sin(phi), rng.uniform(-1.5, 1.5, m)], 1)
        arcs.append(arc + rng.normal(0, 0.1, arc.shape))
    pts = np.concatenate([*arcs, rng.uniform([-30, -30, -1.5], [30, 30, 1.5], (n_out, 3))])
    dup = rng.choice(n, n // 20, replace=False)
    pts[dup] = pts[rng.choice(n, len(dup))]
    return pts[rng.permutation(n)]


def clouds() -> dict[str, np.ndarray]:
    """Named test clouds: sonar-like at several sizes, and the awkward ones."""
    rng = np.random.default_rng(7)
    out = {f"sonar{n}_{s}": sonar_like(rng, n) for n in (50, 321, 735) for s in range(2)}
    out["two"] = rng.normal(0, 1, (2, 3))
    out["five"] = rng.normal(0, 1, (5, 3))
    out["uniform200"] = rng.uniform(0, 60, (200, 3))
    out["lattice"] = np.stack(np.meshgrid(*[np.arange(6.0)] * 3), -1).reshape(-1, 3)  # ties, exact eps
    out["all_same"] = np.ones((40, 3))
    out["flat_line"] = np.stack([np.linspace(0, 30, 60), np.zeros(60), np.zeros(60)], 1)
    out["far_outliers"] = np.concatenate([rng.normal(0, 0.5, (100, 3)), [[50.0, 50, 3], [-40, 45, -2], [0, 0, 400]]])
    out["utm_offset"] = sonar_like(rng, 200) + [4.5e5, 5.3e6, 0.0]
    out["float32"] = sonar_like(rng, 120).astype(np.float32)
    return out


CLOUDS = clouds()
ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.parametrize("name", sorted(CLOUDS))
def test_knn_distances_equal_ckdtree(name):
    p = CLOUDS[name]
    for k in (1, 2, 5, 8, 16, 30):
        if k >= len(p):
            continue
        got = knn_distances(p, k)
        ref = cKDTree(p).query(p, k=k)[0].reshape(len(p), k)
        assert got.shape == (len(p), k) and got.dtype == np.float64
        np.testing.assert_allclose(got, ref, rtol=0, atol=1e-12, err_msg=f"k={k}")
        assert (got[:, 0] == 0.0).all()


def test_knn_distances_on_many_random_clouds():
    rng = np.random.default_rng(11)
    for _ in range(25):
        n = int(rng.integers(6, 400))
        p = sonar_like(rng, n) if rng.random() < 0.7 else rng.normal(0, rng.uniform(0.01, 20), (n, 3))
        k = int(rng.integers(1, min(n, 31)))
        np.testing.assert_allclose(knn_distances(p, k), cKDTree(p).query(p, k=k)[0].reshape(n, k), rtol=0, atol=1e-12)


def test_knn_distances_refuses_k_beyond_the_cloud_and_bad_points():
    assert knn_distances(CLOUDS["five"], 5).shape == (5, 5)  # k == N is still answerable
    with pytest.raises(ValueError):
        knn_distances(CLOUDS["five"], 6)
    with pytest.raises(ValueError):
        knn_distances(np.zeros((0, 3)), 1)
    with pytest.raises(ValueError):
        knn_distances(np.array([[0.0, 0, 0], [np.nan, 0, 0]]), 1)
    with pytest.raises(ValueError):
        knn_distances(np.zeros((4, 2)), 1)


def as_set(pairs: np.ndarray) -> set[tuple[int, int]]:
    return set(map(tuple, pairs.tolist()))


@pytest.mark.parametrize("name", sorted(CLOUDS))
def test_pairs_within_equal_ckdtree_as_a_set(name):
    p = CLOUDS[name]
    for eps in (0.0, 0.25, 1.0, 1.5, 4.0):
        got = pairs_within(p, eps)
        ref = cKDTree(p).query_pairs(eps, output_type="ndarray")
        assert got.dtype == np.int64 and got.shape == (len(ref), 2)
        assert as_set(got) == as_set(ref), f"eps={eps}"
        assert (got[:, 0] < got[:, 1]).all()
        assert np.array_equal(got, got[np.lexsort((got[:, 1], got[:, 0]))])


def test_pairs_within_on_small_and_odd_inputs():
    for n in (0, 1):
        assert pairs_within(np.zeros((n, 3)), 1.0).shape == (0, 2)
    p = CLOUDS["five"]
    for eps in (np.inf, -1.0, np.nan, 1e300):
        assert as_set(pairs_within(p, eps)) == as_set(cKDTree(p).query_pairs(eps, output_type="ndarray"))
    rng = np.random.default_rng(12)
    for _ in range(25):
        n = int(rng.integers(2, 300))
        p = sonar_like(rng, n) if rng.random() < 0.7 else rng.normal(0, rng.uniform(0.01, 20), (n, 3))
        eps = float(rng.uniform(0, 3))
        assert as_set(pairs_within(p, eps)) == as_set(cKDTree(p).query_pairs(eps, output_type="ndarray"))


def scipy_labels(n: int, pairs: np.ndarray) -> np.ndarray:
    graph = coo_matrix((np.ones(len(pairs)), (pairs[:, 0], pairs[:, 1])), shape=(n, n))
    return scipy_components(graph, directed=False)[1]


def test_scipy_numbers_components_by_their_lowest_node():
    rng = np.random.default_rng(13)
    for _ in range(20):
        n = int(rng.integers(1, 80))
        labels = scipy_labels(n, rng.integers(0, n, (int(rng.integers(0, 2 * n)), 2)))
        _, first = np.unique(labels, return_index=True)
        assert np.array_equal(np.unique(labels), np.arange(labels.max() + 1))
        assert (np.diff(first) > 0).all()


def test_connected_components_equal_scipy():
    rng = np.random.default_rng(14)
    for _ in range(60):
        n = int(rng.integers(1, 120))
        pairs = rng.integers(0, n, (int(rng.integers(0, 2 * n)), 2))  # self-loops and repeats included
        got = connected_components(n, pairs)
        assert got.dtype == np.int64
        assert np.array_equal(got, scipy_labels(n, pairs))
    # DBSCAN's use: the graph of a cloud's pairs within eps (long chains along the arcs).
    for name in ("sonar321_0", "sonar735_1", "lattice", "flat_line"):
        p = CLOUDS[name]
        pairs = pairs_within(p, 1.5)
        assert np.array_equal(connected_components(len(p), pairs), scipy_labels(len(p), pairs))
    assert connected_components(0, np.zeros((0, 2), np.int64)).shape == (0,)
    assert np.array_equal(connected_components(4, np.zeros((0, 2), np.int64)), np.arange(4))
    with pytest.raises(ValueError):
        connected_components(3, np.array([[0, 3]]))


def random_costs(rng: np.random.Generator, m: int, n: int) -> np.ndarray:
    """Distances 0-40 m, integer ties, and 1e6 gates on forbidden pairs, as the trackers build them."""
    kind = rng.integers(4)
    cost = rng.uniform(0, 40, (m, n)) if kind < 2 else rng.integers(0, 4, (m, n)).astype(float)
    if kind % 2:
        cost[rng.random((m, n)) < 0.5] = 1e6
    return cost


def assert_same_assignment(cost: np.ndarray) -> None:
    rows, cols = linear_sum_assignment(cost)
    ref_rows, ref_cols = scipy_lsa(cost)
    assert len(rows) == len(cols) == min(cost.shape)
    assert rows.dtype == cols.dtype == np.int64
    assert (np.diff(rows) > 0).all() and len(set(cols.tolist())) == len(cols)
    total, ref_total = cost[rows, cols].sum(), cost[ref_rows, ref_cols].sum()
    assert abs(total - ref_total) <= 1e-9 * max(1.0, abs(ref_total))
    # Ported step for step, so even ties resolve as SciPy resolves them.
    assert np.array_equal(rows, ref_rows) and np.array_equal(cols, ref_cols)


def test_linear_sum_assignment_equals_scipy():
    rng = np.random.default_rng(15)
    for m, n in [(0, 0), (0, 4), (4, 0), (1, 1), (1, 7), (7, 1), (9, 20), (20, 9), (30, 30), (5, 5)]:
        for _ in range(3):
            assert_same_assignment(random_costs(rng, m, n))
    for _ in range(300):
        m, n = (int(x) for x in rng.integers(1, 13, 2))
        assert_same_assignment(random_costs(rng, m, n))
    assert_same_assignment(np.ones((6, 6)))  # constant: SciPy's identity
    assert_same_assignment(np.array([[np.inf, 1.0, 2.0], [3.0, np.inf, 1.0]]))  # inf forbids, feasible
    assert_same_assignment(rng.integers(0, 9, (4, 6)))  # integer input


def test_linear_sum_assignment_refuses_what_scipy_refuses():
    for bad in (np.array([[1.0, np.nan]]), np.array([[1.0, -np.inf], [0.0, 2.0]])):
        with pytest.raises(ValueError, match="invalid numeric entries"):
            linear_sum_assignment(bad)
    with pytest.raises(ValueError, match="infeasible"):
        linear_sum_assignment(np.array([[np.inf, 1.0], [np.inf, 2.0]]))
    with pytest.raises(ValueError, match="2-D"):
        linear_sum_assignment(np.zeros(3))


def test_the_module_imports_no_scipy():
    code = "import sys, services.perception.neighbours; print(sorted(m for m in sys.modules if m.startswith('scipy')))"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True, cwd=ROOT).stdout
    assert out.strip() == "[]"
