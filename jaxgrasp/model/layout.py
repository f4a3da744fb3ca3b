"""Where contacts sit on a fruit: positions, frames and grasp matrices of a layout on any surface (SPEC §3, §12).

The sphere in closed form, the ellipsoid and a mesh by :mod:`.contact` and :mod:`.mesh`; a layout displaced by a
placement error (:func:`displaced_layout`) by where each finger closing along its planned axis first touches.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp

from .contact import contact_frame, contact_pos, displaced_contacts, ellipsoid_contacts
from .grasp import sphere_grasp_matrix
from .mesh import mesh_contacts


def layout_grasp(radius, lat, lon):
    """Contact positions, frames and grasp matrix of a layout: ``(k,) -> G (6, 3k)``."""
    pos = contact_pos(radius, lat, lon)
    frame = contact_frame(lat, lon)
    return pos, frame, sphere_grasp_matrix(radius, lat, lon)  # = grasp_matrix(pos, frame)


def surface_layout(radius, axis_scale, lat, lon, shape="sphere"):
    """Contact positions ``(*, k, 3)`` and frames ``R_OC (*, k, 3, 3)`` on a fruit (SPEC §12): the sphere
    of ``radius (*)``; with ``shape = "ellipsoid"`` the ellipsoid of semi-axes ``radius · axis_scale``;
    with a :class:`~jaxgrasp.model.mesh.FruitMesh` (:attr:`Spec.surface`) that mesh scaled by them."""
    if isinstance(shape, str) and shape == "sphere":
        return contact_pos(jnp.asarray(radius)[..., None], lat, lon), contact_frame(lat, lon)
    semi = jnp.asarray(radius)[..., None] * jnp.asarray(axis_scale)
    if isinstance(shape, str) and shape == "ellipsoid":
        return ellipsoid_contacts(semi, lat, lon)
    return mesh_contacts(shape, semi, lat, lon)


@functools.partial(jax.jit, static_argnames=("shape", "pad_radius"))
def displaced_layout(radius, axis_scale, lat, lon, centre, shape, pad_radius):
    """:func:`jaxgrasp.model.contact.displaced_contacts` on the fruit of :func:`surface_layout`
    (compiled once per shape, layout size and sample count)."""
    return displaced_contacts(lambda la, lo: surface_layout(radius, axis_scale, la, lo, shape), lat, lon, centre,
                              pad_radius)
