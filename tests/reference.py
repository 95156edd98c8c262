"""Straightforward NumPy references written from the formulas of docs/models.md with explicit loops.

Nothing here imports dirigid_jax: these are the independent implementations the library is
compared against.
"""

from __future__ import annotations

import numpy as np


def grasp_terms(rest, grasp):
    """closest (P, G), rho (P, G), theta (P, G) by loops."""
    num_g, num_p = grasp.shape
    closest = np.zeros((num_p, num_g), dtype=int)
    rho = np.zeros((num_p, num_g))
    for i in range(num_p):
        for g in range(num_g):
            best, best_j = np.inf, -1
            for j in range(num_p):
                if grasp[g, j] and rest[i, j] < best:
                    best, best_j = rest[i, j], j
            closest[i, g] = best_j
            rho[i, g] = best
    theta = np.zeros((num_p, num_g))
    for i in range(num_p):
        held = [g for g in range(num_g) if rho[i, g] < 1e-5]
        if held:
            for g in held:
                theta[i, g] = 1.0 / len(held)
        else:
            m = min(rho[i])
            x = [m / rho[i, g] for g in range(num_g)]
            for g in range(num_g):
                theta[i, g] = x[g] / sum(x)
    return closest, rho, theta


def _rot_block(rot, r):
    return np.stack([np.cross(rot[:, n], r) for n in range(3)], axis=1)


def directional_jacobian(points, rest, grasp, pos, rot, twist, k_g, k_d, k_r):
    num_g, num_p = grasp.shape
    closest, rho, theta = grasp_terms(rest, grasp)
    jac = np.zeros((3 * num_p, 6 * num_g))
    for i in range(num_p):
        for g in range(num_g):
            d = points[closest[i, g]] - points[i]
            v = twist[g, :3]
            nd, nv = np.linalg.norm(d), np.linalg.norm(v)
            cos = 1.0 if (nd <= 1e-6 or nv <= 1e-6) else float(d @ v) / (nd * nv)
            alpha = np.exp(k_g * rho[i, g] * (cos - 1.0))
            beta = 1.0 if rho[i, g] < 1e-5 else min(nd / rho[i, g], 1.0) ** k_d
            w_r = np.exp(-k_r * rho[i, g])
            r = points[i] - pos[g]
            block = np.zeros((3, 6))
            block[:, :3] = alpha * beta * np.eye(3)
            block[:, 3:] = w_r * _rot_block(rot[g], r)
            jac[3 * i : 3 * i + 3, 6 * g : 6 * g + 6] = theta[i, g] * block
    return jac


def diminishing_jacobian(points, rest, grasp, pos, rot, k_t, k_r):
    num_g, num_p = grasp.shape
    _, rho, _ = grasp_terms(rest, grasp)
    jac = np.zeros((3 * num_p, 6 * num_g))
    for i in range(num_p):
        for g in range(num_g):
            r = points[i] - pos[g]
            jac[3 * i : 3 * i + 3, 6 * g : 6 * g + 3] = np.exp(-k_t * rho[i, g]) * np.eye(3)
            jac[3 * i : 3 * i + 3, 6 * g + 3 : 6 * g + 6] = np.exp(-k_r * rho[i, g]) * _rot_block(
                rot[g], r
            )
    return jac


def directional_predict(points, rest, grasp, pos, rot, twist, k_g, k_d, k_r):
    """pdot = J(qdot) qdot, reshaped (P, 3)."""
    jac = directional_jacobian(points, rest, grasp, pos, rot, twist, k_g, k_d, k_r)
    return (jac @ twist.reshape(-1)).reshape(-1, 3)


def stretch_ratio(points, rest):
    best = 0.0
    n = len(points)
    for i in range(n):
        for j in range(n):
            if i != j and rest[i, j] > 0:
                best = max(best, np.linalg.norm(points[i] - points[j]) / rest[i, j])
    return best


# --- obstacle SDFs written independently --------------------------------------------------


def sdf_sphere(x, c, r):
    return np.linalg.norm(x - c) - r


def sdf_plane(x, p, n):
    n = n / np.linalg.norm(n)
    return float((x - p) @ n)


def sdf_capsule(x, a, b, r):
    ab = b - a
    t = 0.0 if ab @ ab == 0 else np.clip((x - a) @ ab / (ab @ ab), 0, 1)
    return np.linalg.norm(x - (a + t * ab)) - r


def sdf_cylinder(x, c, axis, r, h):
    axis = axis / np.linalg.norm(axis)
    m = x - c
    s = m @ axis
    radial = np.linalg.norm(m - s * axis)
    dr, da = radial - r, abs(s) - h
    if dr <= 0 and da <= 0:
        return max(dr, da)
    return float(np.hypot(max(dr, 0.0), max(da, 0.0)))


def sdf_box(x, c, half, rot):
    q = np.abs(rot.T @ (x - c)) - half
    outside = np.linalg.norm(np.maximum(q, 0.0))
    return outside + min(q.max(), 0.0)


def union_sdf(x, sdfs):
    return min(f(x) for f in sdfs)


def fd_normal(f, x, h=1e-7):
    g = np.array([(f(x + h * e) - f(x - h * e)) / (2 * h) for e in np.eye(3)])
    return g / np.linalg.norm(g)


def march_entry(f, p, delta, steps=4000):
    """First t of the grid ``linspace(0, 1, steps + 1)[1:]`` with f(p + t delta) < 0, refined by
    bisection from the grid point before it (or None).

    Every SDF here is 1-Lipschitz (an exact distance, or a minimum of exact distances), so where
    f(x) = d > 0 no point within d of x has f < 0: the march does not evaluate the grid points
    within that distance (less one grid step, for rounding). It returns what evaluating every
    grid point returns, to the bit (``uniform_march_entry``; checked in test_obstacles.py).
    """
    ts = np.linspace(0.0, 1.0, steps + 1)
    spacing = np.linalg.norm(delta) / steps  # distance between neighbouring grid points
    k = 1
    while k <= steps:
        d = f(p + ts[k] * delta)
        if d < 0:
            return _bisect(f, p, delta, ts[k - 1], ts[k])
        skip = max(int(d / spacing) - 1, 0) if spacing > 0 else 0
        k += skip + 1
    return None


def uniform_march_entry(f, p, delta, steps=4000):
    """march_entry evaluating every grid point (the definition; slow)."""
    ts = np.linspace(0.0, 1.0, steps + 1)
    for k in range(1, steps + 1):
        if f(p + ts[k] * delta) < 0:
            return _bisect(f, p, delta, ts[k - 1], ts[k])
    return None


def _bisect(f, p, delta, lo, hi):
    for _ in range(80):
        mid = 0.5 * (lo + hi)
        if f(p + mid * delta) < 0:
            hi = mid
        else:
            lo = mid
    return 0.5 * (lo + hi)


def project_point(f, p, v, dt):
    """Eq. 9 by brute force for one point, obstacle given as a union SDF function."""
    delta = v * dt
    if f(p) <= 0:
        n = fd_normal(f, p)
        if v @ n < 0:
            return v - (v @ n) * n
        return v
    t = march_entry(f, p, delta)
    if t is None or t >= 1.0:
        return v
    n = fd_normal(f, p + t * delta)
    return v - (1.0 - t) * (v @ n) * n
