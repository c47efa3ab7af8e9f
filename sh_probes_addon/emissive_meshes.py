"""Planar emissive meshes as analytic area lamps (bpy-free; docs/lamps.md, "Emissive meshes").

A small bright emitter seen by a probe is a sharp feature that SH of low order blur and that
interpolation between probes smears (issue 11: the demo room's ceiling panel). A flat rectangle or
regular disc of uniform radiance L is exactly what Cycles' area lamp models: an area lamp of area A with
``normalize`` on has radiance strength / (pi A), so strength = pi A L. ``emitter_shape`` recognises such
a mesh from its world-space vertices, and ``emitter_lamps`` builds one AREA ``lamps.Lamp`` per emitting
side that some probe faces (Cycles' emission shader emits on both sides). The bake then hides the mesh
from the capture's camera rays as a holdout (black, not transparent: the surface behind it stays hidden)
and keeps its light on walls in the capture, so nothing is counted twice.
"""

import math
from typing import NamedTuple

import numpy as np

from .lamps import Lamp, resolve_mode

__all__ = ["EmitterShape", "emitter_shape", "emitter_lamps", "MIN_DISC_VERTICES"]

MIN_DISC_VERTICES = 8  # fewer rim vertices: not a disc (a regular polygon stands in for it by equal area)
_RELATIVE_TOLERANCE = 1e-4  # of the shape's size: planarity, right angles, equal radii, equal area


class EmitterShape(NamedTuple):
    """A flat emitter in world space: ``shape`` 'RECTANGLE' or 'DISK', its ``centre``, unit in-plane axes
    ``x_axis`` and ``y_axis``, unit ``normal`` (x cross y), and the Lamp's ``size`` and ``size_y`` (for a
    disc the diameter of the circle of the polygon's area)."""

    shape: str
    centre: np.ndarray
    x_axis: np.ndarray
    y_axis: np.ndarray
    normal: np.ndarray
    size: float
    size_y: float

    @property
    def area(self):
        return self.size * self.size_y * (math.pi / 4.0 if self.shape == "DISK" else 1.0)


def emitter_shape(vertices, face_area, facing=None):
    """The EmitterShape of a mesh whose distinct world ``vertices`` (M, 3) outline a flat rectangle (4 corners)
    or a regular polygon of at least MIN_DISC_VERTICES rim vertices (a centre vertex allowed), and whose faces'
    total area ``face_area`` fills that outline; None for anything else. Its normal points to the side of
    ``facing`` (the faces' normal, (3,)) when given."""
    points = np.unique(np.round(np.asarray(vertices, dtype=np.float64), 9), axis=0)
    if len(points) < 4:
        return None
    centre = points.mean(axis=0)
    offsets = points - centre
    scale = float(np.max(np.linalg.norm(offsets, axis=1)))
    if scale == 0.0:
        return None
    tolerance = _RELATIVE_TOLERANCE * scale
    _, _, rows = np.linalg.svd(offsets)
    normal = rows[2]
    if np.max(np.abs(offsets @ normal)) > tolerance:
        return None
    if len(points) == 4:
        shape = _rectangle(points, normal, tolerance)
    else:
        shape = _disc(points, centre, normal, tolerance)
    if shape is None or abs(shape.area - face_area) > _RELATIVE_TOLERANCE * shape.area * 10.0:
        return None
    if facing is not None and float(np.dot(shape.normal, facing)) < 0.0:
        shape = shape._replace(y_axis=-shape.y_axis, normal=-shape.normal)
    return shape


def _rectangle(points, normal, tolerance):
    centre = points.mean(axis=0)
    u = points[0] - centre
    u /= np.linalg.norm(u)
    v = np.cross(normal, u)
    angles = np.arctan2((points - centre) @ v, (points - centre) @ u)
    corners = points[np.argsort(angles)]
    edges = np.roll(corners, -1, axis=0) - corners
    if np.max(np.linalg.norm(edges + np.roll(edges, -2, axis=0), axis=1)) > tolerance:
        return None  # opposite edges differ: not a parallelogram
    width, height = float(np.linalg.norm(edges[0])), float(np.linalg.norm(edges[1]))
    if abs(float(np.dot(edges[0], edges[1]))) > tolerance * max(width, height):
        return None  # not a right angle
    x_axis = edges[0] / width
    y_axis = edges[1] / height
    return EmitterShape("RECTANGLE", centre, x_axis, y_axis, np.cross(x_axis, y_axis), width, height)


def _disc(points, centre, normal, tolerance):
    radii = np.linalg.norm(points - centre, axis=1)
    rim = points[radii > tolerance]
    if len(points) - len(rim) > 1 or len(rim) < MIN_DISC_VERTICES:
        return None
    radius = float(np.mean(np.linalg.norm(rim - centre, axis=1)))
    if np.max(np.abs(np.linalg.norm(rim - centre, axis=1) - radius)) > tolerance:
        return None
    x_axis = (rim[0] - centre) / np.linalg.norm(rim[0] - centre)
    y_axis = np.cross(normal, x_axis)
    angles = np.sort(np.arctan2((rim - centre) @ y_axis, (rim - centre) @ x_axis))
    steps = np.diff(np.append(angles, angles[0] + 2.0 * math.pi))
    count = len(rim)
    if np.max(np.abs(steps - 2.0 * math.pi / count)) * radius > tolerance:
        return None  # not a regular polygon
    area = 0.5 * count * radius**2 * math.sin(2.0 * math.pi / count)
    diameter = 2.0 * math.sqrt(area / math.pi)
    return EmitterShape("DISK", centre, x_axis, y_axis, normal, diameter, diameter)


def emitter_lamps(shape, radiance, name, probe_positions, lamp_mode):
    """AREA lamps standing in for a two-sided emitter ``shape`` of uniform ``radiance`` (3,): one per side
    that at least one of ``probe_positions`` (n, 3) lies in front of (a side no probe faces lights
    nothing the volume holds). Named '``name`` (front)' (along ``shape.normal``) and '``name`` (back)'.
    ``lamp_mode`` is the bake's (``lamps.resolve_mode``)."""
    positions = np.asarray(probe_positions, dtype=np.float64).reshape(-1, 3)
    heights = (positions - shape.centre) @ shape.normal
    margin = _RELATIVE_TOLERANCE * max(shape.size, shape.size_y)
    lamps = []
    for side, facing in (("front", 1.0), ("back", -1.0)):
        if not np.any(facing * heights > margin):
            continue
        emission = facing * shape.normal  # the light leaves along this side's normal: the lamp's -Z
        z_axis = -emission
        x_axis = shape.x_axis
        y_axis = np.cross(z_axis, x_axis)
        matrix = np.eye(4)
        matrix[:3, 0], matrix[:3, 1], matrix[:3, 2], matrix[:3, 3] = x_axis, y_axis, z_axis, shape.centre
        lamps.append(Lamp(
            kind="AREA", name=f"{name} ({side})", color=tuple(float(c) for c in radiance),
            power=math.pi * shape.area, matrix_world=matrix, shape=shape.shape, size=shape.size,
            size_y=shape.size_y, normalize=True, mode=resolve_mode("AREA", lamp_mode)))
    return lamps
