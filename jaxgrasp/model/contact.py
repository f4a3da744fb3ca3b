"""Contact points, normals and frames on the fruit (SPEC §3, §12).

The fruit is a sphere of radius r centred at the origin of the fruit frame {O}, or an
ellipsoid ``x²/a² + y²/b² + z²/c² = 1`` (:func:`ellipsoid_contacts`).
Contact i at latitude/longitude (lat, lon) has

* outward normal ``n = (cos lat cos lon, cos lat sin lon, sin lat)``,
* position ``p = r n``,
* contact frame {C}: ``z = −n`` (into the fruit), ``x = (−sin lon, cos lon, 0)``
  (east), ``y = z × x``; the rotation ``R_OC`` has columns x, y, z (right-handed).

A contact force ``(f_x, f_y, f_z)`` in {C} has normal (squeezing) part ``f_z`` and
tangential part ``(f_x, f_y)``.
"""

from __future__ import annotations

import jax.numpy as jnp

from ..numerics import sincos_table


def contact_normal(lat: jnp.ndarray, lon: jnp.ndarray) -> jnp.ndarray:
    """Outward unit normal at (lat, lon) in {O}: ``(*) -> (*, 3)``."""
    sl, cl, so, co = sincos_table(lat, lon)
    return jnp.stack([cl * co, cl * so, sl], axis=-1)


def contact_pos(radius: jnp.ndarray, lat: jnp.ndarray, lon: jnp.ndarray) -> jnp.ndarray:
    """Contact position ``r n`` in {O}: radius broadcasts against ``(*)``, ``-> (*, 3)``."""
    return jnp.asarray(radius)[..., None] * contact_normal(lat, lon)


def frame_axes(lat: jnp.ndarray, lon: jnp.ndarray):
    """The contact frame's axes x, y, z in {O}, each a tuple of three ``(*)`` components,
    from one table of sines and cosines: x = (−sin lon, cos lon, 0), z = −n and
    y = z × x = (sin lat cos lon, sin lat sin lon, −cos lat)."""
    sl, cl, so, co = sincos_table(lat, lon)
    zero = jnp.zeros_like(sl)
    return (-so, co, zero), (sl * co, sl * so, -cl), (-cl * co, -cl * so, -sl)


def contact_frame(lat: jnp.ndarray, lon: jnp.ndarray) -> jnp.ndarray:
    """Rotation ``R_OC`` of the contact frame: ``(*) -> (*, 3, 3)``, columns x, y, z."""
    lat, lon = jnp.broadcast_arrays(jnp.asarray(lat, dtype=float), jnp.asarray(lon, dtype=float))
    return jnp.stack([jnp.stack(axis, axis=-1) for axis in frame_axes(lat, lon)], axis=-1)


def ellipsoid_contacts(semi_axes, lat: jnp.ndarray, lon: jnp.ndarray):
    """Contact positions ``(*, 3)`` and frames ``R_OC (*, 3, 3)`` on the ellipsoid of ``semi_axes (*, 3)``.

    SPEC §12: contact (lat, lon) is where the ray from the centre along the sphere's normal
    ``d = n_s(lat, lon)`` meets the surface, ``p = d / ‖d / (a, b, c)‖`` (an ellipsoid is star-shaped
    about its centre); the outward normal is ``∇(x²/a² + y²/b² + z²/c²)`` normalised; the frame's
    z is −n, its x the sphere's east vector projected onto the tangent plane, y = z × x. For
    a = b = c these are the sphere's p, n and frame. Smooth in (lat, lon) and in the semi-axes.
    """
    lat, lon = jnp.broadcast_arrays(jnp.asarray(lat, dtype=float), jnp.asarray(lon, dtype=float))
    ax = jnp.asarray(semi_axes, dtype=lat.dtype)[..., None, :]  # (*, 1, 3) against (*, k, 3)
    d = contact_normal(lat, lon)
    p = d / jnp.linalg.norm(d / ax, axis=-1, keepdims=True)
    g = p / (ax * ax)
    return p, surface_frame(g / jnp.linalg.norm(g, axis=-1, keepdims=True), lat, lon)


def surface_frame(n, lat, lon):
    """The contact frame ``R_OC (*, 3, 3)`` at outward unit normal ``n (*, 3)`` of contact (lat, lon):
    z = −n, x the sphere's east vector projected onto the tangent plane, y = z × x (SPEC §12)."""
    east = jnp.stack(frame_axes(lat, lon)[0], axis=-1)
    x = east - jnp.sum(east * n, axis=-1, keepdims=True) * n
    x = x / jnp.linalg.norm(x, axis=-1, keepdims=True)
    z = -n
    return jnp.stack([x, jnp.cross(z, x), z], axis=-1)


def angular_separation(normals: jnp.ndarray) -> jnp.ndarray:
    """Pairwise great-circle angles between unit normals: ``(*, k, 3) -> (*, k, k)`` (rad).

    Computed with atan2(|a×b|, a·b), accurate at small and large angles; the
    diagonal is 0.
    """
    a = normals[..., :, None, :]
    b = normals[..., None, :, :]
    cross = jnp.cross(a, b)
    sq = jnp.sum(cross * cross, axis=-1)
    safe = jnp.where(sq > 0, sq, 1.0)
    sin = jnp.where(sq > 0, jnp.sqrt(safe), 0.0)
    return jnp.arctan2(sin, jnp.sum(a * b, axis=-1))


def displaced_contacts(surface, lat, lon, centre, pad_radius, iterations: int = 12):
    """Where fingers aimed at a layout touch the fruit when its centre is off by ``centre`` (SPEC §11–12).

    ``surface(lat, lon) -> (pos (*, 3), R_OC (*, 3, 3))`` is the fruit's surface in its own frame
    (a star-shaped fruit, contacts along the ray from the centroid; the outward normal is
    ``−R_OC[..., 2]``). Finger i's pad (a sphere of ``pad_radius``) was placed touching the planned
    point ``p_i`` with its centre ``q_i = p_i + ρ n_i``, and closes along its planned axis: its centre
    travels ``q_i − t n_i``. The fruit sits at ``centre (*, 3)``; the pad touches it at the
    surface point ``P(u)`` of ray direction u where ``centre + P(u) + ρ N(u) = q_i − t n_i``, three
    equations in u (two tangent coordinates about the planned ray) and t, solved by Newton's method
    from the planned contact (``t = 0``, exact at ``centre = 0``). On a sphere of radius r this is
    the closed form ``t = r + ρ − s`` of :func:`jaxgrasp.model.uncertainty.displaced_normals`.

    ``lat, lon (k,)``; returns ``lat, lon (*, k)`` of the touched points in the fruit frame, the pad
    centres ``(*, k, 3)`` in the aim frame (where the finger stops on first touch) and
    ``converged (*, k)``; unconverged contacts (the axis misses the fruit, or a step left its
    basin) have NaN coordinates. Batched, jit-compatible and differentiable within a mesh triangle.
    """
    import jax

    lat, lon = jnp.asarray(lat, dtype=float), jnp.asarray(lon, dtype=float)
    c = jnp.asarray(centre, dtype=lat.dtype)
    p0, R0 = surface(lat, lon)  # (k, 3), (k, 3, 3)
    n0 = -R0[..., 2]
    q0 = p0 + pad_radius * n0
    d0 = contact_normal(lat, lon)
    e1 = jnp.stack(frame_axes(lat, lon)[0], axis=-1)
    e2 = jnp.cross(d0, e1)
    scale = jnp.max(jnp.linalg.norm(q0, axis=-1))

    def coords(z, i):
        u = d0[i] + z[0] * e1[i] + z[1] * e2[i]
        u = u / jnp.linalg.norm(u)
        return jnp.arcsin(jnp.clip(u[2], -1.0, 1.0)), jnp.arctan2(u[1], u[0])

    def residual(z, i, ci):
        la, lo = coords(z, i)
        p, R = surface(la[None], lo[None])
        return ci + p[0] - pad_radius * R[0, :, 2] - (q0[i] - z[2] * n0[i])

    def one(i, ci):
        def step(z, _):
            F = residual(z, i, ci)
            J = jax.jacfwd(residual)(z, i, ci)
            return z - jnp.linalg.solve(J, F), None

        z, _ = jax.lax.scan(step, jnp.zeros(3, lat.dtype), None, length=iterations)
        ok = jnp.linalg.norm(residual(z, i, ci)) <= 1e-5 * scale
        la, lo = coords(z, i)
        nan = jnp.asarray(jnp.nan, lat.dtype)
        return (jnp.where(ok, la, nan), jnp.where(ok, lo, nan),
                jnp.where(ok, q0[i] - z[2] * n0[i], nan), ok)

    batch = c.shape[:-1]
    flat = c.reshape(-1, 3)
    idx = jnp.arange(lat.shape[-1])
    la, lo, q, ok = jax.vmap(lambda ci: jax.vmap(lambda i: one(i, ci))(idx))(flat)
    k = lat.shape[-1]
    return la.reshape(batch + (k,)), lo.reshape(batch + (k,)), q.reshape(batch + (k, 3)), ok.reshape(batch + (k,))
