"""Tasks: voxel graph, Dijkstra fields, correspondences, desired motion, error -- against
straightforward independent computations; the log format; the closed loop's clipping."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.sparse.csgraph
from jax.test_util import check_grads

from dirigid_jax import obstacles as ob
from dirigid_jax.logs import Log, load_log, save_log
from dirigid_jax.tasks import DIRECT, FIXED, Task, field_grid, trilinear
from tests.helpers import task_spec

BOX = ob.Box([0.0, 0.0, 0.0], [0.1, 0.1, 0.1])


def test_graph_nodes_avoid_obstacles_and_edges_are_26_connected():
    t = Task(task_spec(), BOX)
    g = t.graph
    assert np.all(np.abs(g.nodes).max(axis=1) > 0.1 + 0.002 - 1e-12)  # outside the grown box
    degrees = np.diff((g.graph + g.graph.T).tocsr().indptr)
    assert degrees.max() == 26
    lengths = (g.graph + g.graph.T).data
    steps = lengths / g.step
    for s in steps:
        assert min(abs(s - 1), abs(s - np.sqrt(2)), abs(s - np.sqrt(3))) < 1e-9


def test_fields_equal_an_independent_dijkstra_and_next_nodes_descend():
    t = Task(task_spec(), BOX)
    g = t.graph
    # Independent: shortest paths from the cover points' nodes with scipy's own predecessors.
    dist, pred = scipy.sparse.csgraph.dijkstra(
        g.graph, directed=False, indices=t._cover_node, return_predecessors=True
    )
    np.testing.assert_allclose(t.dist, dist + t._cover_link[:, None], rtol=1e-6)
    rng = np.random.default_rng(0)
    nodes = rng.integers(0, g.num_nodes, 200)
    for c in range(t.spec.num_cover):
        cover = np.full(len(nodes), c)
        nxt = t.next_node(cover, nodes)
        # The next node lies on a shortest path (ties between neighbours are possible, so it is
        # not always scipy's predecessor, but it is one step of a shortest path).
        d_now = dist[c, nodes]
        d_next = dist[c, nxt]
        edge = np.linalg.norm(g.nodes[nxt] - g.nodes[nodes], axis=1)
        ok = np.isfinite(d_now)
        np.testing.assert_allclose((d_next + edge)[ok], d_now[ok], atol=1e-9)
        assert np.all(d_next[ok] < d_now[ok] + 1e-12)
        # scipy's predecessor is at the same distance as ours along its own edge.
        p = pred[c, nodes[ok]]
        has = p >= 0
        via = dist[c, p[has]] + np.linalg.norm(g.nodes[p[has]] - g.nodes[nodes[ok][has]], axis=1)
        np.testing.assert_allclose(via, d_now[ok][has], atol=1e-9)


def test_desired_motion_and_error_distance_correspondence():
    t = Task(task_spec(), BOX)
    pts = np.array([[0.25, 0.2, 0.0], [-0.25, -0.25, 0.0], [0.0, 0.21, 0.05]])
    motion, w = t.desired_motion(pts)
    idx, dist = t.correspondence(pts)
    # Independent: each cover point takes the point of least graph distance.
    for c in range(2):
        cells, link = t.graph.nearest(pts)
        d = np.where(
            np.linalg.norm(t.spec.cover[c] - pts, axis=1) <= np.sqrt(2) * 0.05,
            np.linalg.norm(t.spec.cover[c] - pts, axis=1),
            t.dist[c, cells] + link,
        )
        assert idx[c] == np.argmin(d) and dist[c] == pytest.approx(d.min())
    cov = t.covered(pts)
    assert cov.tolist() == [False, True]  # point 2 sits 1 cm from cover 1, within both bounds
    assert t.error(pts) == pytest.approx(dist[0])
    # Only point idx[0] has a desired motion: toward cover 0 (one grid step or less).
    moving = np.flatnonzero(np.linalg.norm(motion, axis=1) > 0)
    assert moving.tolist() == [int(idx[0])]
    step = motion[idx[0]] * t.spec.scale_factor * t.dt
    assert 0 < np.linalg.norm(step) <= np.sqrt(3) * 0.05 + 1e-9
    assert np.linalg.norm(pts[idx[0]] + step - t.spec.cover[0]) < dist[0]
    assert w[idx[0]] == pytest.approx(dist[0]) and w.sum() == pytest.approx(dist[0])


def test_fixed_and_direct_correspondences():
    cover = np.array([[0.2, 0.0, 0.0], [0.2, 0.1, 0.0]])
    fixed = Task(task_spec(FIXED, cover), BOX)
    pts = np.array([[0.2, 0.1, 0.0], [0.2, 0.0, 0.0]])  # swapped: point i is far from cover i
    idx, d = fixed.correspondence(pts)
    assert idx.tolist() == [0, 1] and np.all(d > 0.09)
    with pytest.raises(ValueError, match="one per cover point"):
        fixed.correspondence(pts[:1])
    direct = Task(task_spec(DIRECT, cover), BOX)
    idx, d = direct.correspondence(pts)
    assert idx.tolist() == [1, 0] and np.allclose(d, 0.0)
    motion, _ = direct.desired_motion(pts + np.array([0.0, 0.0, 0.05]))  # 5 cm above: pulled
    np.testing.assert_allclose(motion, np.tile([0, 0, -0.05], (2, 1)) / (10.0 * 0.01), atol=1e-12)
    assert direct.error(pts) == 0.0 and direct.done(pts)


def test_fields_are_cached_on_disk(tmp_path, monkeypatch):
    monkeypatch.setenv("DIRIGID_CACHE", str(tmp_path))
    a = Task(task_spec(name="cached"), BOX)
    files = list((tmp_path / "fields").glob("cached-*.npz"))
    assert len(files) == 1
    b = Task(task_spec(name="cached"), BOX)
    np.testing.assert_array_equal(a.dist, b.dist)


def test_trilinear_field_is_exact_on_nodes_and_differentiable():
    t = Task(task_spec(), BOX)
    grid = jnp.asarray(field_grid(t))
    g = t.graph
    node = g.nodes[10]
    val = trilinear(grid, jnp.asarray(g.origin), g.step, jnp.asarray(node))
    np.testing.assert_allclose(val, t.dist[:, 10], rtol=1e-6)
    x = jnp.asarray(node + np.array([0.013, -0.021, 0.007]))
    check_grads(
        lambda y: trilinear(grid, jnp.asarray(g.origin), g.step, y).sum(),
        (x,),
        1,
        modes=("rev",),
        eps=1e-4,
    )
    assert bool(
        jnp.all(jnp.isfinite(jax.grad(lambda y: trilinear(grid, g.origin, g.step, y)[0])(x)))
    )


def test_bad_task_specs_are_named():
    with pytest.raises(ValueError, match="correspondence"):
        task_spec("nearest")
    with pytest.raises(ValueError, match="workspace"):
        task_spec(workspace=((0, 0, 0), (0, 1, 1)))
    with pytest.raises(ValueError, match="grid_step"):
        task_spec(grid_step=0.0)


def _log(t=3, p=4, g=2):
    rng = np.random.default_rng(0)
    arrays = {
        "points": rng.standard_normal((t + 1, p, 3)),
        "gripper_pos": rng.standard_normal((t + 1, g, 3)),
        "gripper_rot": np.tile(np.eye(3), (t + 1, g, 1, 1)),
        "twist": rng.standard_normal((t, g, 6)),
        "twist_cmd": rng.standard_normal((t, g, 6)),
        "gamma": np.ones(t + 1),
        "task_error": np.zeros(t + 1),
        "rest_distances": np.ones((p, p)) - np.eye(p),
        "grasp": np.eye(g, p, dtype=bool),
        "dt": np.asarray(0.01),
        "gamma_s": np.asarray(1.1),
        "s_s": np.asarray(0.4),
        "dq_max": np.asarray(0.002),
    }
    return Log(arrays, ob.to_description((BOX, ob.Plane([0, 0, -1], [0, 0, 1]))), {"scene": "x"})


def test_log_round_trip_and_missing_arrays(tmp_path):
    log = _log()
    p = save_log(tmp_path / "run.npz", log)
    back = load_log(p)
    for k, v in log.arrays.items():
        np.testing.assert_array_equal(back.arrays[k], v)
    assert back.meta == {"scene": "x"} and back.num_steps == 3
    rebuilt = back.obstacles()
    assert isinstance(rebuilt[0], ob.Box) and isinstance(rebuilt[1], ob.Plane)
    np.testing.assert_allclose(rebuilt[0].half_extents, BOX.half_extents)
    np.testing.assert_allclose(back.velocities(), np.diff(log.points, axis=0) / 0.01)
    broken = dict(log.arrays)
    del broken["twist"]
    np.savez(tmp_path / "broken.npz", **broken)
    with pytest.raises(ValueError, match=r"missing array\(s\) \['twist'\]"):
        load_log(tmp_path / "broken.npz")
    with pytest.raises(ValueError, match="no log file"):
        load_log(tmp_path / "nothing.npz")
    # Files that are not .npz logs: empty, not a zip, a bare .npy array, a pickle-only archive.
    (tmp_path / "empty.npz").write_bytes(b"")
    (tmp_path / "text.npz").write_text("not a log")
    np.save(tmp_path / "array.npy", np.zeros(3))
    np.savez(tmp_path / "objects.npz", x=np.array([{"a": 1}], dtype=object))
    (tmp_path / "damaged.npz").write_bytes((tmp_path / "run.npz").read_bytes()[:200])
    for name in ("empty.npz", "text.npz", "array.npy", "objects.npz", "damaged.npz"):
        with pytest.raises(ValueError, match=r"not a readable \.npz log"):
            load_log(tmp_path / name)
    bad = _log()
    bad.arrays["gamma"] = np.ones(7)
    with pytest.raises(ValueError, match="gamma"):
        save_log(tmp_path / "bad.npz", bad)


def test_pairwise_distances_equal_numpy_norm_to_the_last_bit():
    from dirigid_jax.tasks import _pairwise_distances

    rng = np.random.default_rng(3)
    a = rng.normal(size=(41, 3)) * 0.3
    b = np.concatenate([rng.normal(size=(57, 3)), a[:5]])  # coincident rows too
    expected = np.linalg.norm(a[:, None, :] - b[None, :, :], axis=-1)
    got = _pairwise_distances(a, b)
    assert got.shape == (41, 62)
    assert np.array_equal(got, expected)


def test_nearest_k_equals_the_first_k_of_a_full_sort():
    from dirigid_jax.horizon import _nearest_k

    rng = np.random.default_rng(4)
    d = rng.uniform(size=(30, 200))
    for k in (1, 4, 16, 17, 199, 200, 250):  # both sides of the argmin / partition switch
        got = _nearest_k(d, k)
        assert np.array_equal(got, np.argsort(d, axis=1, kind="stable")[:, :k])
    tied = np.round(d * 5) / 5  # many exact ties
    for k in (1, 6, 16):  # up to 16: ties to the lower index, as a stable sort
        assert np.array_equal(_nearest_k(tied, k), np.argsort(tied, axis=1, kind="stable")[:, :k])
    got = _nearest_k(tied, 40)  # beyond: the k smallest values, nearest first
    assert np.array_equal(np.take_along_axis(tied, got, 1), np.sort(tied, axis=1)[:, :40])
    far = np.where(rng.uniform(size=d.shape) < 0.98, np.inf, d)  # unreachable: rows with < k finite
    assert np.any(np.sum(np.isfinite(far), axis=1) < 6)
    for k in (6, 16):  # still k distinct indices in stable-sort order
        assert np.array_equal(_nearest_k(far, k), np.argsort(far, axis=1, kind="stable")[:, :k])


def test_covered_and_correspondence_distances_equal_the_plain_formulas_to_the_last_bit():
    """The per-coordinate covered test and the in-place distance merge give the flags and
    distances of the plain (C, P, 3) formulas exactly (the experiments' numbers rest on it)."""
    rng = np.random.default_rng(11)
    cover = rng.uniform(-0.25, 0.25, (40, 3))
    normals = rng.normal(size=(40, 3))
    t = Task(task_spec(cover=cover, normals=normals, name="test-covered-plain"), BOX)
    s = t.spec
    for k in range(6):
        pts = rng.uniform(-0.3, 0.3, (120, 3))
        if k % 2:  # many points right at the cover points: flags of both values
            pts[:60] = cover[rng.integers(0, 40, 60)] + rng.normal(size=(60, 3)) * 0.01
        rel = pts[None, :, :] - s.cover[:, None, :]
        along = np.einsum("cpk,ck->cp", rel, s.normals)
        perp = np.linalg.norm(rel - along[..., None] * s.normals[:, None, :], axis=-1)
        flags = np.any((perp <= s.distance_to_normal) & (np.abs(along) <= s.along_normal), axis=1)
        assert np.array_equal(t.covered(pts), flags)
        assert k % 2 == 0 or flags.any()
        euclid = np.linalg.norm(s.cover[:, None, :] - pts[None, :, :], axis=-1)
        cells, link = t.graph.nearest(pts)
        plain = np.where(euclid <= np.sqrt(2) * s.grid_step, euclid, t.dist[:, cells] + link)
        assert np.array_equal(t.correspondence_distances(pts), plain)


def test_task_keeps_the_last_points_results_without_sharing_them():
    """The closed loop asks three times per step for the same points: computed once, returned
    as copies (a caller's change does not reach the next call), recomputed for new points."""
    t = Task(task_spec(name="test-memo"), BOX)
    rng = np.random.default_rng(12)
    pts = rng.uniform(-0.3, 0.3, (30, 3))
    pts[0] = t.spec.cover[1] + [0.0, 0.0, 0.005]  # cover point 1 covered
    calls = {"covered": 0, "correspondence": 0}
    for name in calls:
        inner = getattr(t, f"_{name}")

        def counted(p, inner=inner, name=name):
            calls[name] += 1
            return inner(p)

        setattr(t, f"_{name}", counted)
    cov, (idx, dist) = t.covered(pts), t.correspondence(pts)
    err = t.error(pts)
    t.desired_motion(pts)
    assert t.done(pts) == (err < t.spec.done_threshold)
    assert calls == {"covered": 1, "correspondence": 1}
    cov[:] = False
    idx[:] = -1
    dist[:] = np.nan
    assert t.covered(pts)[1] and np.all(t.correspondence(pts)[0] >= 0) and t.error(pts) == err
    moved = pts.copy()
    moved[0] += 0.2  # no longer at cover point 1
    assert not t.covered(moved)[1]
    assert calls == {"covered": 2, "correspondence": 1}
    assert t.covered(pts)[1] and calls["covered"] == 3


def test_task_results_stay_right_when_threads_share_a_task():
    from concurrent.futures import ThreadPoolExecutor

    t = Task(task_spec(name="test-memo"), BOX)
    rng = np.random.default_rng(13)
    sets = [rng.uniform(-0.3, 0.3, (25, 3)) for _ in range(4)]
    for k, pts in enumerate(sets):
        pts[k] = t.spec.cover[k % 2] + [0.0, 0.0, 0.004]
    expected = [(t.covered(p), t.correspondence(p)[1], t.error(p)) for p in sets]

    def check(i: int) -> bool:
        k = i % len(sets)
        cov, (_, dist), err = t.covered(sets[k]), t.correspondence(sets[k]), t.error(sets[k])
        e = expected[k]
        return np.array_equal(cov, e[0]) and np.array_equal(dist, e[1]) and err == e[2]

    with ThreadPoolExecutor(4) as pool:
        assert all(pool.map(check, range(400)))


def _line_task(corr):
    """Cover points along y (normals across it, and two along it), for the error bound."""
    ys = np.linspace(-0.25, 0.25, 11)
    cover = np.stack([np.full_like(ys, 0.2), ys, np.zeros_like(ys)], axis=1)
    normals = np.tile([1.0, 0.0, 0.0], (len(ys), 1))
    normals[[0, -1]] = [[0.0, 0.6, 0.8], [0.0, -1.0, 0.0]]
    return task_spec(corr, cover, normals=normals)


@pytest.mark.parametrize("corr", ["distance", FIXED, DIRECT])
def test_error_bound_and_floor_never_exceed_the_task_error(corr):
    t = Task(_line_task(corr), BOX)
    u = np.array([0.0, 1.0, 0.0])
    rng = np.random.default_rng(3)
    n = t.spec.num_cover
    tight = 0
    for k in range(60):
        # A short segment of points along a random direction, near the cover line or far
        # from it; a third of the states put points on cover points (covered ones).
        centre = np.array([0.2, 0.0, 0.0]) + rng.normal(scale=[0.05, 0.15, 0.05])
        d = rng.normal(size=3)
        pts = centre + np.outer(np.linspace(-0.5, 0.5, n), d / np.linalg.norm(d)) * rng.uniform(
            0.02, 0.3
        )
        if k % 3 == 0:
            pts[: n // 2] = t.spec.cover[: n // 2] + rng.normal(scale=0.002, size=(n // 2, 3))
        err, bound = t.error(pts), t.error_bound(pts, u)
        extent = float(np.ptp(pts @ u))
        # The error's fields are float32 (6e-8 relative on distances below 1 m, 11 points).
        assert bound <= err + 1e-6
        assert t.error_floor(extent, u) <= bound + 1e-12
        tight += bound > 0.5 * err > 0
    assert tight > 0  # the bound is not vacuous: within 2x of the error in some states
    # A point on every cover point but the last, 15 mm from it along its normal (-y): all
    # covered (error 0 but for the direct task's 15 mm), the last although outside the span.
    pts = t.spec.cover - [0.0, 0.015, 0.0] * (np.arange(n) == n - 1)[:, None]
    assert t.error_bound(pts, u) <= t.error(pts) + 1e-6


def test_error_floor_is_the_minimum_over_interval_centres():
    t = Task(_line_task("distance"), BOX)
    u = np.array([0.0, 2.0, 0.0])  # normalised by the method
    c = t.spec.cover[:, 1]
    slack = np.full(len(c), t.spec.distance_to_normal)
    slack[0] = 0.02 * 0.6 + 0.01 * 0.8  # normal (0, 0.6, 0.8): along 0.6, across 0.8
    slack[-1] = 0.02  # normal along y: only along_normal
    for extent in (0.0, 0.05, 0.2, 0.45):
        # Independent: a dense scan of the interval's centre with the plain per-point sum.
        y0 = np.linspace(-0.6, 0.6, 24001)
        gap = np.maximum(np.abs(c[None, :] - y0[:, None]) - extent / 2, 0.0)
        dense = np.maximum(gap - slack[None, :], 0.0).sum(axis=1).min()
        floor = t.error_floor(extent, u)
        assert floor <= dense + 1e-12 and dense <= floor + len(c) * (y0[1] - y0[0])
    assert t.error_floor(0.5, u) == 0.0  # every cover point within reach of a 0.5 m span
    floors = [t.error_floor(e, u) for e in np.linspace(0.0, 0.5, 11)]
    assert np.all(np.diff(floors) <= 0) and floors[0] > 0


def test_error_bound_and_floor_name_bad_input():
    t = Task(_line_task("distance"), BOX)
    pts = np.zeros((4, 3))
    for args, name in (
        ((pts, [0.0, 0.0, 0.0]), "direction"),
        ((pts, [0.0, 1.0]), "direction"),
        ((np.zeros((4, 2)), [0.0, 1.0, 0.0]), "points"),
        (("abc", [0.0, 1.0, 0.0]), "points"),
        ((np.full((4, 3), np.nan), [0.0, 1.0, 0.0]), "points"),
    ):
        with pytest.raises(ValueError, match=name):
            t.error_bound(*args)
    with pytest.raises(ValueError, match="extent"):
        t.error_floor(-0.1, [0.0, 1.0, 0.0])
    with pytest.raises(ValueError, match="direction"):
        t.error_floor(0.1, [np.nan, 1.0, 0.0])
