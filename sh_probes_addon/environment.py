"""Distant lighting projected straight into SH, bpy-free: a constant colour, an equirect panorama or a
cube map of six faces, looked up through a linear direction map (Blender's Mapping node), times a
colour and a strength. docs/quality.md ("Distant lighting") describes what a world may contain.

Blender's Environment Texture looks up the image at ``normalize(M d)`` for the world direction ``d``
(M the product of the Mapping nodes in front of it, identity without one), and its equirect lookup
puts +X at the image centre, +Y a quarter width from the left and +Z along the top row: exactly the
layout of ``sh.equirect_directions`` for an image whose rows run top to bottom (as OpenEXR returns
them; ``bpy`` image pixels run bottom to top). So every texel of the image, seen along its lookup
direction e with its exact solid angle, is the radiance arriving from d = normalize(M^-1 e); the
change of variables multiplies its solid angle by |det M^-1| / |M^-1 e|^3 (1 for a rotation).
"""

import math

import numpy as np

from . import sh
from .errors import SHProbesError
from .settings import BakeSettings
from .sh.checks import band_limit, finite_array
from .volume import ProbeVolume, local_from_grid

__all__ = [
    "MAPPING_TYPES",
    "euler_xyz_matrix",
    "mapping_matrix",
    "project_environment",
    "constant_environment",
    "one_probe_volume",
]

MAPPING_TYPES = ("POINT", "TEXTURE", "VECTOR", "NORMAL")


def euler_xyz_matrix(rotation):
    """(3, 3) rotation of Blender's XYZ Euler angles (radians): R = Rz Ry Rx, applied to column vectors."""
    x, y, z = (float(angle) for angle in finite_array("rotation", rotation))
    cx, sx, cy, sy, cz, sz = math.cos(x), math.sin(x), math.cos(y), math.sin(y), math.cos(z), math.sin(z)
    rx = np.array([[1.0, 0.0, 0.0], [0.0, cx, -sx], [0.0, sx, cx]])
    ry = np.array([[cy, 0.0, sy], [0.0, 1.0, 0.0], [-sy, 0.0, cy]])
    rz = np.array([[cz, -sz, 0.0], [sz, cz, 0.0], [0.0, 0.0, 1.0]])
    return rz @ ry @ rx


def mapping_matrix(vector_type, location, rotation, scale):
    """The linear map (3, 3) a Mapping node applies to a direction, as Cycles evaluates it:

    POINT R (S v) + L, TEXTURE R^T (v - L) / S, VECTOR R (S v), NORMAL normalize(R (v / S)),
    with R = ``euler_xyz_matrix(rotation)`` and S = diag(scale). The lookup normalises the result,
    so NORMAL's normalisation is immaterial. A non-zero location (POINT, TEXTURE) moves the lookup
    off the origin, which no linear map of directions can express, and a zero scale folds the sphere
    flat: both raise SHProbesError.
    """
    if vector_type not in MAPPING_TYPES:
        raise SHProbesError(f"Mapping node type must be one of {', '.join(MAPPING_TYPES)}, got {vector_type!r}")
    rotation_matrix = euler_xyz_matrix(rotation)
    scale = finite_array("scale", scale)
    if vector_type in ("POINT", "TEXTURE") and np.any(finite_array("location", location) != 0.0):
        raise SHProbesError(
            "a Mapping node with a non-zero Location shifts the environment lookup off the world origin, "
            "which is not a rotation or scaling of directions; set Location to 0 or use a Vector-type Mapping"
        )
    if np.any(scale == 0.0):
        raise SHProbesError("a Mapping node with a zero Scale component flattens the environment; use a non-zero scale")
    if vector_type in ("POINT", "VECTOR"):
        return rotation_matrix @ np.diag(scale)
    if vector_type == "TEXTURE":
        return np.diag(1.0 / scale) @ rotation_matrix.T
    return rotation_matrix @ np.diag(1.0 / scale)


def project_environment(lmax, image=None, faces=None, lookup_from_world=None, multiplier=(1.0, 1.0, 1.0)):
    """SH (K, 3) float64 of the radiance an environment sends towards the world origin.

    Exactly one of ``image`` (H, W, 3): an equirect panorama in Blender's layout, rows top to bottom,
    and ``faces`` (6, n, n, 3): a cube map in the layout of ``sh.CUBEMAP_FACES``, both linear
    radiance in Cycles' units. ``lookup_from_world`` (3, 3): the direction map M in front of the
    texture (identity by default), invertible. ``multiplier`` (3,): colour times strength.
    Texels keep their exact solid angles; a non-rotation M weights them by the exact Jacobian at
    the texel centre.
    """
    lmax = band_limit("lmax", lmax)
    if (image is None) == (faces is None):
        raise ValueError("pass exactly one of image and faces")
    if image is not None:
        values = finite_array("image", image)
        if values.ndim != 3 or values.shape[2] != 3:
            raise ValueError(f"image must be (H, W, 3), got shape {values.shape}")
        directions = sh.equirect_directions(*values.shape[:2])
        solid_angles = sh.equirect_solid_angles(*values.shape[:2])
    else:
        values = finite_array("faces", faces)
        n = values.shape[1] if values.ndim == 4 else 0
        if values.shape != (6, n, n, 3):
            raise ValueError(f"faces must be (6, n, n, 3), got shape {values.shape}")
        directions = sh.cubemap_directions(n)
        solid_angles = np.broadcast_to(sh.cubemap_solid_angles(n), (6, n, n))
    multiplier = finite_array("multiplier", multiplier)
    if multiplier.shape != (3,):
        raise ValueError(f"multiplier must have 3 components, got shape {multiplier.shape}")
    directions = directions.reshape(-1, 3)
    weights = solid_angles.ravel()
    if lookup_from_world is not None:
        forward = finite_array("lookup_from_world", lookup_from_world)
        if forward.shape != (3, 3) or abs(np.linalg.det(forward)) < 1e-12 * max(1.0, np.abs(forward).max()) ** 3:
            raise ValueError("lookup_from_world must be an invertible (3, 3) matrix")
        world_from_lookup = np.linalg.inv(forward)
        unnormalised = directions @ world_from_lookup.T
        length = np.linalg.norm(unnormalised, axis=-1)
        weights = weights * abs(np.linalg.det(world_from_lookup)) / length**3
        directions = unnormalised / length[:, None]
    return sh.project_samples(directions, values.reshape(-1, 3), weights, lmax) * multiplier


def constant_environment(color, lmax):
    """SH (K, 3) of a uniform environment of radiance ``color`` (3,): only L00 = color sqrt(4 pi)."""
    lmax = band_limit("lmax", lmax)
    color = finite_array("color", color)
    if color.shape != (3,):
        raise ValueError(f"color must have 3 components, got shape {color.shape}")
    coefficients = np.zeros((sh.coeff_count(lmax), 3))
    coefficients[0] = color * math.sqrt(4.0 * math.pi)
    return coefficients


def one_probe_volume(coefficients, location=(0.0, 0.0, 0.0), size=1.0, metadata=None):
    """A 1 x 1 x 1 ProbeVolume holding distant light ``coefficients`` (K, 3) (the same at every point).

    The probe sits at ``location`` in a box of half-width ``size``; there are no gradients (distant
    light does not change with position). ``metadata`` (dict) records where the light came from.
    """
    coefficients = finite_array("coefficients", coefficients)
    lmax = math.isqrt(coefficients.shape[0]) - 1
    if coefficients.ndim != 2 or coefficients.shape != (sh.coeff_count(lmax), 3):
        raise ValueError(f"coefficients must be (K, 3) with K a square, got shape {coefficients.shape}")
    world_from_local = np.eye(4)
    world_from_local[:3, 3] = finite_array("location", location)
    settings = BakeSettings(resolution=(1, 1, 1), lmax=lmax, gradient_mode="NONE", include_lamps=False)
    return ProbeVolume(
        resolution=(1, 1, 1),
        world_from_grid=world_from_local @ local_from_grid((1, 1, 1), size),
        lmax=lmax,
        coefficients=coefficients.reshape(1, 1, 1, -1, 3).astype(np.float32),
        settings=settings.to_dict(),
        metadata=dict(metadata or {}),
    )
