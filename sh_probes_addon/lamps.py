"""Blender lamps as analytic light sources in Cycles' units (bpy-free).

Camera rays do not see Cycles lamps, so a probe capture misses their direct light; this module adds
it in closed form. Every lamp is a uniform-radiance shape seen from the query point:

- SUN: a cap of half angle ``angle / 2`` about the lamp's +Z axis (light travels along -Z), or a
  Dirac when ``angle`` is 0. Irradiance at normal incidence is the strength (W/m^2).
- POINT / SPOT: a sphere of radius ``radius`` (``shadow_soft_size``); with Blender's soft falloff
  (the default) Cycles uses a disc of that radius facing the point instead, i.e. a cap with
  tan(half angle) = r / d rather than sin(half angle) = r / d. SPOT multiplies by Cycles' cone
  attenuation, evaluated for the direction from the lamp's centre to the point.
- AREA: in SH, a uniform cap about the emitter's vector irradiance with the emitter's solid angle and
  vector irradiance (bands 0 and 1 exact; disk and ellipse as equal-area 64-gons); on the fly, a
  rectangle's irradiance is its polygon clipped to the normal's hemisphere (exact everywhere) and a round
  shape's the cap's (exact for every normal that sees the whole emitter); one-sided, emitting towards
  the lamp's -Z. ``spread`` is taken as 180 degrees.

Each kind's maths (emitter scale, SH, irradiance) is one class (``_Sun``, ``_Point``, ``_Spot``,
``_Area``) in the ``_MODELS`` table; the caps and polygons they are built from are in ``lamp_shapes``.
``direct_irradiance`` evaluates a lamp's model without SH truncation: what an on-the-fly lamp adds at a
query point. ``exact_irradiance`` does the same from an area lamp's true polygon rather than its cap,
for tests and calibration. docs/lamps.md derives the
units and the approximations.
"""

import math
from dataclasses import dataclass, field, fields, replace

import numpy as np

from . import lamp_shapes, sh
from .sh.checks import band_limit, finite_array, unit_vectors

__all__ = ["Lamp", "LAMP_KINDS", "AREA_SHAPES", "CLIPPED_AREA_SHAPES", "STORAGE_MODES", "AUTO_ON_THE_FLY_LIMIT",
           "add_shadowed_lamps", "default_mode", "resolve_mode", "limit_on_the_fly"]

AREA_SHAPES = ("SQUARE", "RECTANGLE", "DISK", "ELLIPSE")
# The shapes whose on-the-fly irradiance is their polygon clipped to the normal's hemisphere (exact); DISK
# and ELLIPSE keep the cap, as their clipped 64-gon would cost the preview 64 clipped edges (docs/lamps.md).
CLIPPED_AREA_SHAPES = ("SQUARE", "RECTANGLE")
STORAGE_MODES = ("BAKED", "ON_THE_FLY")  # a lamp's storage; the bake's lamp_mode adds AUTO (settings.LAMP_MODES)

# Vertices of the polygon standing in for DISK and ELLIPSE lamps (equal area): 64 in the SH model,
# where the vector-irradiance error is ~1e-4, and 1024 for exact_irradiance (~1e-7).
_ROUND_VERTICES = 64
_ROUND_VERTICES_EXACT = 1024
# AUTO stores at most this many lamps on the fly (the strongest); each adds 4.4% to a Cycles frame that
# shows the preview everywhere (benchmarks/lamp_storage.py, docs/lamps.md).
AUTO_ON_THE_FLY_LIMIT = 8
# Points the area model takes at a time, as its per-edge Jacobians take N x M x 9 floats.
_AREA_POINTS_AT_ONCE = 2048


def default_mode(kind):
    """How a lamp of ``kind`` is stored by default: ON_THE_FLY, every kind. Measured on the benchmark
    scenes (benchmarks/lamp_storage.py, docs/lamps.md) on the fly is the more accurate storage for sun,
    point, spot and every area shape; ``limit_on_the_fly`` bakes the weakest lamps beyond a count."""
    if kind not in LAMP_KINDS:
        raise ValueError(f"kind must be one of {', '.join(LAMP_KINDS)}, got {kind!r}")
    return "ON_THE_FLY"


def limit_on_the_fly(lamps, positions, limit=AUTO_ON_THE_FLY_LIMIT):
    """AUTO's storage for ``lamps``: at most ``limit`` of them ON_THE_FLY, those that light ``positions``
    (n, 3) most (mean of their unshadowed band-0 SH over the points, summed over RGB); the others BAKED.
    Each on-the-fly lamp costs the preview node group the same again (docs/lamps.md), a baked one nothing.
    Returns a new list in the same order."""
    on_the_fly = [number for number, lamp in enumerate(lamps) if lamp.mode == "ON_THE_FLY"]
    if len(on_the_fly) <= limit:
        return list(lamps)
    strength = np.array([lamps[number].sh(positions, 0)[:, 0, :].sum(axis=-1).mean() for number in on_the_fly])
    kept = {on_the_fly[rank] for rank in np.argsort(-strength, kind="stable")[:limit]}
    return [lamp if lamp.mode != "ON_THE_FLY" or number in kept else replace(lamp, mode="BAKED")
            for number, lamp in enumerate(lamps)]


def add_shadowed_lamps(coefficients, gradient, lamps, visibility, positions, lmax):
    """``coefficients`` (n, K, 3) (and ``gradient`` (n, 3, K, 3) unless None) plus the SH of every lamp
    of ``lamps`` at ``positions`` (n, 3), each times its row of ``visibility`` (len(lamps), n): the
    direct light a bake stores for its baked lamps, and an export that bakes on-the-fly lamps in."""
    for lamp, seen in zip(lamps, np.asarray(visibility, dtype=np.float64)):
        if gradient is None:
            coefficients = coefficients + seen[:, None, None] * lamp.sh(positions, lmax)
        else:
            value, slope = lamp.sh_and_gradient(positions, lmax)
            coefficients = coefficients + seen[:, None, None] * value
            gradient = gradient + seen[:, None, None, None] * slope
    return coefficients, gradient


def resolve_mode(kind, lamp_mode):
    """The storage mode for a lamp of ``kind`` under the bake's ``lamp_mode`` ('AUTO', 'BAKED', 'ON_THE_FLY')."""
    if lamp_mode == "AUTO":
        return default_mode(kind)
    if lamp_mode not in STORAGE_MODES:
        raise ValueError(f"lamp_mode must be AUTO, {' or '.join(STORAGE_MODES)}, got {lamp_mode!r}")
    return lamp_mode


# One class per lamp kind: all of a kind's maths in one place. Each takes the Lamp it models and gives
# ``emitter_scale`` (strength to emitter radiance, as Cycles computes it), ``unit_sh`` (SH (N, K) of the
# kind's shape at unit emitter radiance and, if asked, its gradient (N, 3, K)) and ``unit_irradiance``
# (the unshadowed irradiance (N,) at unit radiance; ``exact`` asks an area lamp for its true polygon).
# A new kind is a new class here and a row of _MODELS (and a row of blender/preview_lamps.KINDS).


class _Sun:
    """A cap of half angle ``angle / 2`` about the lamp's +Z axis, or a Dirac when ``angle`` is 0."""

    @staticmethod
    def emitter_scale(lamp):
        """1 / (pi sin^2(angle/2)); 1 with ``normalize`` off or a Dirac sun."""
        half = 0.5 * lamp.angle
        return 1.0 / (math.pi * math.sin(half) ** 2) if (lamp.normalize and half > 0.0) else 1.0

    @staticmethod
    def unit_sh(lamp, points, lmax, gradient):
        incident = -lamp.emission_direction  # light arrives from the lamp's +Z side
        if lamp.angle == 0.0:
            coefficients = sh.directional(incident, lmax)
        else:
            coefficients = sh.disc(incident, 0.5 * lamp.angle, lmax)
        count = len(points)
        return np.broadcast_to(coefficients, (count, coefficients.size)).copy(), (
            np.zeros((count, 3, coefficients.size)) if gradient else None)

    @staticmethod
    def unit_irradiance(lamp, points, normals, exact):
        incident = -lamp.emission_direction
        cosine = normals @ incident
        if lamp.angle == 0.0:
            return np.maximum(cosine, 0.0)
        return lamp_shapes.cap_irradiance(cosine, np.full(len(points), 0.5 * lamp.angle))


class _Point:
    """A sphere of radius ``radius``; with soft falloff a disc of that radius facing the point; a Dirac
    of intensity falling as 1/d^2 when the radius is 0."""

    @staticmethod
    def emitter_scale(lamp):
        """1 / (4 pi^2 r^2), or 1 / (4 pi) when r = 0; 1 / pi with ``normalize`` off."""
        if not lamp.normalize:
            return 1.0 / math.pi
        return 1.0 / (4.0 * math.pi**2 * lamp.radius**2) if lamp.radius > 0.0 else 1.0 / (4.0 * math.pi)

    @staticmethod
    def unit_sh(lamp, points, lmax, gradient):
        center = lamp.position
        if lamp.radius > 0.0 and not lamp.soft_falloff:
            coefficients, grad = sh.sphere_light(center, lamp.radius, points, lmax)
            return coefficients, (grad if gradient else None)
        offset = center - points
        distance = np.linalg.norm(offset, axis=-1)
        seen = distance > 0.0  # at the lamp's centre the direction is undefined: no light there
        safe = np.where(seen, distance, 1.0)
        axis = np.where(seen[:, None], offset / safe[:, None], [0.0, 0.0, 1.0])
        axis_jacobian = -(np.eye(3) - axis[:, :, None] * axis[:, None, :]) / safe[:, None, None]
        if lamp.radius == 0.0:
            # A Dirac of weight 1/d^2 (intensity falloff) towards the lamp.
            opening, opening_gradient = np.zeros(len(points)), np.zeros((len(points), 3))
            weight, weight_gradient = 1.0 / safe**2, 2.0 * axis / safe[:, None] ** 3
        else:
            # Soft falloff: a disc of radius r facing the point, a cap with cos(tau) = d / sqrt(d^2 + r^2).
            hypotenuse = np.hypot(distance, lamp.radius)
            opening = lamp.radius**2 / (hypotenuse * (hypotenuse + distance))
            opening_gradient = lamp.radius**2 * axis / hypotenuse[:, None] ** 3
            weight, weight_gradient = 2.0 * np.pi * opening, 2.0 * np.pi * opening_gradient
        derivatives = (axis_jacobian, opening_gradient, weight_gradient) if gradient else None
        coefficients, grad = lamp_shapes.lobe_sh(axis, opening, weight, lmax, derivatives)
        coefficients = np.where(seen[:, None], coefficients, 0.0)
        return coefficients, (np.where(seen[:, None, None], grad, 0.0) if gradient else None)

    @staticmethod
    def unit_irradiance(lamp, points, normals, exact):
        offset = lamp.position - points
        distance = np.linalg.norm(offset, axis=-1)
        cosine = np.einsum("na,na->n", normals, offset) / np.maximum(distance, 1e-300)
        if lamp.radius == 0.0:
            return np.where(distance > 0.0, np.maximum(cosine, 0.0) / np.maximum(distance, 1e-300) ** 2, 0.0)
        if lamp.soft_falloff:
            return lamp_shapes.cap_irradiance(cosine, np.arctan2(lamp.radius, distance))
        outside = distance > lamp.radius
        tau = np.arcsin(np.where(outside, lamp.radius / np.maximum(distance, lamp.radius), 1.0))
        return np.where(outside, lamp_shapes.cap_irradiance(cosine, tau), np.pi)


class _Spot(_Point):
    """The point lamp's shape times Cycles' cone factor for the direction from its centre to the point."""

    @staticmethod
    def unit_sh(lamp, points, lmax, gradient):
        coefficients, grad = _Point.unit_sh(lamp, points, lmax, gradient)
        attenuation, attenuation_gradient = _Spot.factor(lamp, points)
        if gradient:
            grad = attenuation[:, None, None] * grad + attenuation_gradient[:, :, None] * coefficients[:, None, :]
        return attenuation[:, None] * coefficients, grad

    @staticmethod
    def unit_irradiance(lamp, points, normals, exact):
        return _Point.unit_irradiance(lamp, points, normals, exact) * _Spot.factor(lamp, points)[0]

    @staticmethod
    def factor(lamp, points):
        """The cone factor and its gradient, or 1 inside a sphere light (Cycles applies no cone there)."""
        factor, gradient = lamp.spot_attenuation(points, gradient=True)
        if lamp.radius > 0.0 and not lamp.soft_falloff:
            inside = np.linalg.norm(points - lamp.position, axis=-1) <= lamp.radius
            factor, gradient = np.where(inside, 1.0, factor), np.where(inside[:, None], 0.0, gradient)
        return factor, gradient


class _Area:
    """A uniform cap about the emitter's vector irradiance with the emitter's solid angle, one-sided
    towards the lamp's -Z, for SH; irradiance from the rectangle clipped to the normal's hemisphere (exact)
    or, for DISK and ELLIPSE, from the cap; ``exact`` irradiance clips the true polygon point by point."""

    @staticmethod
    def emitter_scale(lamp):
        """1 / (pi A), A the emitter's area in world units (object scale included); 1 / pi with
        ``normalize`` off."""
        area = lamp.emitter_area()
        if area == 0.0:
            return 0.0
        return 1.0 / (math.pi * area) if lamp.normalize else 1.0 / math.pi

    @staticmethod
    def unit_sh(lamp, points, lmax, gradient):
        """The lamp's polygon as the uniform cap with its solid angle and vector irradiance (bands 0, 1 exact),
        in batches of points so the per-edge Jacobians stay small."""
        count = len(points)
        coefficients = np.zeros((count, sh.coeff_count(lmax)))
        grad = np.zeros((count, 3, coefficients.shape[1])) if gradient else None
        if lamp.emitter_area() == 0.0:
            return coefficients, grad
        polygon = lamp.emitter_polygon()
        lit = np.flatnonzero(_Area.lit(lamp, points))
        for start in range(0, len(lit), _AREA_POINTS_AT_ONCE):
            rows = lit[start:start + _AREA_POINTS_AT_ONCE]
            cap, cap_gradient = lamp_shapes.polygon_cap_sh(polygon, points[rows], lmax, gradient)
            coefficients[rows] = cap
            if gradient:
                grad[rows] = cap_gradient
        return coefficients, grad

    @staticmethod
    def unit_irradiance(lamp, points, normals, exact):
        out = np.zeros(len(points))
        if lamp.emitter_area() == 0.0:
            return out
        if exact:
            polygon = lamp.emitter_polygon(_ROUND_VERTICES_EXACT)
            for number in np.flatnonzero(_Area.lit(lamp, points)):
                clipped = lamp_shapes.clip_to_hemisphere(polygon - points[number], normals[number])
                if len(clipped) >= 3:
                    vector, _ = lamp_shapes.vector_irradiance(clipped, np.zeros((1, 3)), jacobian=False)
                    out[number] = max(float(vector[0] @ normals[number]), 0.0)
            return out
        polygon = lamp.emitter_polygon()
        lit = np.flatnonzero(_Area.lit(lamp, points))
        for start in range(0, len(lit), _AREA_POINTS_AT_ONCE):
            rows = lit[start:start + _AREA_POINTS_AT_ONCE]
            if lamp.shape in CLIPPED_AREA_SHAPES:
                out[rows] = lamp_shapes.clipped_polygon_irradiance(polygon, points[rows], normals[rows])
                continue
            vector, _ = lamp_shapes.vector_irradiance(polygon, points[rows], jacobian=False)
            length = np.linalg.norm(vector, axis=-1)
            axis = vector / np.maximum(length, 1e-300)[:, None]
            tau = np.arcsin(np.sqrt(np.clip(length / np.pi, 0.0, 1.0)))
            out[rows] = lamp_shapes.cap_irradiance(np.einsum("na,na->n", normals[rows], axis), tau)
        return out

    @staticmethod
    def lit(lamp, points):
        """(N,) bool: points strictly on the emitting (-Z) side of an AREA lamp's plane."""
        return (points - lamp.position) @ lamp.emission_direction > 0.0


_MODELS = {"SUN": _Sun, "POINT": _Point, "SPOT": _Spot, "AREA": _Area}
LAMP_KINDS = tuple(_MODELS)


def _identity():
    return tuple(tuple(1.0 if i == j else 0.0 for j in range(4)) for i in range(4))


@dataclass
class Lamp:
    """One Blender lamp in world space, with Blender's own parameters.

    ``color`` linear RGB (times the blackbody colour when the light uses a temperature), ``power``
    the light's ``energy`` field (W; W/m^2 for SUN), ``exposure`` scales it by 2^exposure as Cycles
    does, ``normalize`` is the light's "Normalize" toggle (power independent of size), and
    ``soft_falloff`` Blender's point/spot "Soft Falloff". ``matrix_world`` is the object's (4, 4)
    world matrix, row-major: position in the last column, emission along its -Z column.
    ``cast_shadow`` False means shadow rays are skipped (visibility 1). ``spread`` (AREA, radians)
    is recorded but treated as pi. ``mode`` is 'BAKED' or 'ON_THE_FLY' (default: ``default_mode``).
    """

    kind: str
    name: str = ""
    color: tuple = (1.0, 1.0, 1.0)
    power: float = 1.0
    matrix_world: tuple = field(default_factory=_identity)
    radius: float = 0.0
    angle: float = 0.0
    spot_size: float = math.radians(45.0)
    spot_blend: float = 0.15
    shape: str = "SQUARE"
    size: float = 1.0
    size_y: float = 1.0
    mode: str = ""
    exposure: float = 0.0
    normalize: bool = True
    soft_falloff: bool = True
    cast_shadow: bool = True
    spread: float = math.pi

    def __post_init__(self):
        if self.kind not in LAMP_KINDS:
            raise ValueError(f"kind must be one of {', '.join(LAMP_KINDS)}, got {self.kind!r}")
        self.name = str(self.name)
        color = finite_array("color", self.color)
        if color.shape != (3,):
            raise ValueError(f"color must have 3 components, got shape {color.shape}")
        self.color = tuple(float(c) for c in color)
        matrix = finite_array("matrix_world", self.matrix_world)
        if matrix.shape != (4, 4):
            raise ValueError(f"matrix_world must be 4 x 4, got shape {matrix.shape}")
        self.matrix_world = tuple(tuple(float(v) for v in row) for row in matrix)
        for name in ("power", "radius", "angle", "spot_size", "spot_blend", "size", "size_y", "exposure", "spread"):
            value = float(finite_array(name, getattr(self, name)))
            setattr(self, name, value)
        for name in ("radius", "size", "size_y", "spot_blend", "spread"):
            if getattr(self, name) < 0.0:
                raise ValueError(f"{name} must be >= 0, got {getattr(self, name)}")
        if not 0.0 <= self.angle <= math.pi:
            raise ValueError(f"angle must lie in [0, pi] radians, got {self.angle}")
        if not 0.0 < self.spot_size <= math.pi:
            raise ValueError(f"spot_size must lie in (0, pi] radians, got {self.spot_size}")
        if self.shape not in AREA_SHAPES:
            raise ValueError(f"shape must be one of {', '.join(AREA_SHAPES)}, got {self.shape!r}")
        self.mode = self.mode or default_mode(self.kind)
        if self.mode not in STORAGE_MODES:
            raise ValueError(f"mode must be {' or '.join(STORAGE_MODES)}, got {self.mode!r}")
        self.normalize, self.soft_falloff, self.cast_shadow = (
            bool(self.normalize), bool(self.soft_falloff), bool(self.cast_shadow))

    # Serialisation ---------------------------------------------------------------------------------

    def to_dict(self):
        """JSON-ready dict of every field (tuples become lists)."""
        out = {}
        for item in fields(self):
            value = getattr(self, item.name)
            if item.name == "matrix_world":
                value = [list(row) for row in value]
            elif isinstance(value, tuple):
                value = list(value)
            out[item.name] = value
        return out

    @classmethod
    def from_dict(cls, data):
        """Inverse of ``to_dict``. Unknown keys raise ValueError (a newer file needs a newer add-on);
        missing optional keys take their defaults."""
        known = {item.name for item in fields(cls)}
        unknown = sorted(set(data) - known)
        if unknown:
            raise ValueError(f"unknown lamp fields: {', '.join(unknown)}")
        return cls(**dict(data))

    # Geometry and units ----------------------------------------------------------------------------

    @property
    def matrix(self):
        """matrix_world as a (4, 4) float64 array."""
        return np.array(self.matrix_world, dtype=np.float64)

    @property
    def position(self):
        """(3,) world position of the lamp's origin."""
        return self.matrix[:3, 3].copy()

    @property
    def emission_direction(self):
        """(3,) unit vector the light travels along: the lamp's -Z axis in world space."""
        return unit_vectors("matrix_world's Z axis", -self.matrix[:3, 2])

    @property
    def strength(self):
        """(3,) Cycles' light strength: color * power * 2^exposure."""
        return np.asarray(self.color) * self.power * 2.0**self.exposure

    def emitter_scale(self):
        """The scalar factor from ``strength`` to the emitter's radiance (its intensity for a point or spot
        of radius 0, its irradiance at normal incidence for a sun of angle 0), as Cycles computes it
        (each kind's formula: its class's ``emitter_scale``)."""
        return _MODELS[self.kind].emitter_scale(self)

    def emitter_area(self):
        """World-space area of an AREA lamp's emitter (m^2), object scale included."""
        width, height = self._extents()
        area = width * height
        return area * math.pi / 4.0 if self.shape in ("DISK", "ELLIPSE") else area

    @property
    def emitter_size(self):
        """(width, height) of an AREA lamp's emitter along its local x and y, before object scale."""
        return self.size, (self.size_y if self.shape in ("RECTANGLE", "ELLIPSE") else self.size)

    def _extents(self):
        matrix, (width, height) = self.matrix, self.emitter_size
        return width * float(np.linalg.norm(matrix[:3, 0])), height * float(np.linalg.norm(matrix[:3, 1]))

    def emitter_polygon(self, round_vertices=_ROUND_VERTICES):
        """(M, 3) world vertices of an AREA lamp's emitter, counter-clockwise about its +Z axis.
        DISK and ELLIPSE become equal-area regular ``round_vertices``-gons in their own frame."""
        matrix, (width, height) = self.matrix, self.emitter_size
        if self.shape in ("DISK", "ELLIPSE"):
            phi = 2.0 * np.pi * np.arange(round_vertices) / round_vertices
            scale = math.sqrt(math.pi / (0.5 * round_vertices * math.sin(2.0 * math.pi / round_vertices)))
            local = 0.5 * scale * np.stack([width * np.cos(phi), height * np.sin(phi)], axis=-1)
        else:
            local = 0.5 * np.array([[-1.0, -1.0], [1.0, -1.0], [1.0, 1.0], [-1.0, 1.0]]) * [width, height]
        # Counter-clockwise about the lamp's +Z, the orientation lamp_shapes.vector_irradiance needs for points on the
        # lit (-Z) side; mirrored object axes flip the lit side with respect to x and y, so reverse then.
        handed = np.dot(np.cross(matrix[:3, 0], matrix[:3, 1]), matrix[:3, 2])
        if handed < 0.0:
            local = local[::-1]
        homogeneous = np.concatenate([local, np.zeros((len(local), 1)), np.ones((len(local), 1))], axis=1)
        return homogeneous @ matrix[:3].T

    def spot_frame(self):
        """(3, 3) rows mapping a world offset from the lamp to Cycles' spot-local frame (u, v, w = -Z),
        each axis divided by the object's scale along it, so non-uniform scale squashes the cone."""
        matrix = self.matrix
        rows = []
        for column, sign in ((0, 1.0), (1, 1.0), (2, -1.0)):
            axis = sign * matrix[:3, column]
            length = float(np.linalg.norm(axis))
            if length == 0.0:
                raise ValueError("matrix_world has a zero-length axis")
            rows.append(axis / length**2)
        return np.array(rows)

    # SH ----------------------------------------------------------------------------------------------

    def sh(self, points, lmax):
        """Unshadowed incident radiance SH of the lamp at ``points`` (N, 3): (N, K, 3) float64, K = (lmax+1)^2."""
        unit, _ = _MODELS[self.kind].unit_sh(self, _points(points), band_limit("lmax", lmax), gradient=False)
        return unit[:, :, None] * self._colour_scale()

    def sh_gradient(self, points, lmax):
        """Closed-form d sh / d point: (N, 3, K, 3) float64, [n, a, k, c] = d coeff[k, c] / d x_a (per metre)."""
        _, gradient = _MODELS[self.kind].unit_sh(self, _points(points), band_limit("lmax", lmax), gradient=True)
        return gradient[..., None] * self._colour_scale()

    def sh_and_gradient(self, points, lmax):
        """(sh (N, K, 3), sh_gradient (N, 3, K, 3)) computed together."""
        unit, gradient = _MODELS[self.kind].unit_sh(self, _points(points), band_limit("lmax", lmax), gradient=True)
        scale = self._colour_scale()
        return unit[:, :, None] * scale, gradient[..., None] * scale

    def _colour_scale(self):
        return self.strength * self.emitter_scale()

    def spot_attenuation(self, points, gradient=False):
        """Cycles' spot cone factor (N,) for the direction from the lamp to each point, and (gradient=True)
        its gradient (N, 3). smoothstep((cos psi - cos(spot_size/2)) / ((1 - cos(spot_size/2)) spot_blend)),
        psi measured from the lamp's -Z in its scaled local frame; a hard edge when spot_blend is 0."""
        points = _points(points)
        local = (points - self.position) @ self.spot_frame().T
        length = np.maximum(np.linalg.norm(local, axis=-1), 1e-300)
        cosine = local[:, 2] / length
        cos_half = math.cos(0.5 * self.spot_size)
        if self.spot_blend == 0.0:
            factor = (cosine > cos_half).astype(np.float64)
            slope = np.zeros_like(factor)
        else:
            sharpness = 1.0 / ((1.0 - cos_half) * self.spot_blend)
            x = np.clip((cosine - cos_half) * sharpness, 0.0, 1.0)
            factor = x * x * (3.0 - 2.0 * x)
            slope = 6.0 * x * (1.0 - x) * sharpness
        if not gradient:
            return factor
        cosine_gradient = (np.array([0.0, 0.0, 1.0]) - cosine[:, None] * local / length[:, None]) / length[:, None]
        return factor, slope[:, None] * (cosine_gradient @ self.spot_frame())

    # Exact irradiance --------------------------------------------------------------------------------

    def exact_irradiance(self, points, normals):
        """Unshadowed direct irradiance (N, 3) without SH truncation, in Cycles' units.

        Caps (sun disc, sphere, soft-falloff disc) use Snyder's closed form for a uniform cap cut by the
        normal's horizon; Diracs are max(0, n.w) times their irradiance; AREA lamps integrate their true
        polygon (Lambert's formula after clipping it to the normal's hemisphere; disk and ellipse as
        1024-gons). SPOT uses the cone factor of the direction to its centre, like ``sh``.
        """
        return self._unshadowed_irradiance(points, normals, exact=True)

    def direct_irradiance(self, points, normals):
        """Unshadowed direct irradiance (N, 3) as ``ProbeVolume.irradiance`` adds an on-the-fly lamp: the
        lamp's model at infinite SH order, so no band truncation (at order 2 a small source is off by up to
        8% in front of it and lights surfaces facing away).

        As ``exact_irradiance``, evaluated for all points at once (``exact_irradiance`` clips the polygon
        point by point): SQUARE and RECTANGLE lamps clip their rectangle to the normal's hemisphere in closed
        form (``lamp_shapes.clipped_polygon_irradiance``); DISK and ELLIPSE use the unit-radiance cap about
        the emitter's vector irradiance V with pi sin^2(tau) = |V|, exact for every normal that sees the
        whole emitter (E = n . V).
        """
        return self._unshadowed_irradiance(points, normals, exact=False)

    def _unshadowed_irradiance(self, points, normals, exact):
        points = _points(points)
        normals = unit_vectors("normals", normals)
        if normals.shape != points.shape:
            raise ValueError(f"normals must have the shape of points {points.shape}, got {normals.shape}")
        unit = _MODELS[self.kind].unit_irradiance(self, points, normals, exact)
        return unit[:, None] * self._colour_scale()


# Helpers -----------------------------------------------------------------------------------------------


def _points(points):
    array = finite_array("points", points)
    if array.ndim != 2 or array.shape[1] != 3:
        raise ValueError(f"points must have shape (N, 3), got {array.shape}")
    return array


