"""Contact points, normals and frames on a spherical fruit (SPEC §3).

The fruit is a sphere of radius r centred at the origin of the fruit frame {O}.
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
