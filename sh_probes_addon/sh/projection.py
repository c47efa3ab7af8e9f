"""Projection of sampled radiance onto the SH basis: scattered samples, equirect panoramas, cube maps.

Layouts and solid angles are documented in docs/conventions.md ("Projection").
"""

import numpy as np

from .basis import coeff_count, evaluate
from .checks import band_limit, finite_array, unit_vectors

__all__ = [
    "project_samples",
    "equirect_directions",
    "equirect_solid_angles",
    "project_equirect",
    "CUBEMAP_FACES",
    "cubemap_directions",
    "cubemap_solid_angles",
    "cubemap_solid_angles_approx",
    "project_cubemap",
]

# Samples are projected in blocks: 16k samples keep the recurrence's temporaries (128 KB each) in
# cache, and the float64 basis matrix of a block never exceeds 64 MB (that bounds lmax >= 22).
BLOCK_SAMPLES = 16384
BLOCK_BYTES = 64 * 2**20

# Face order and orientation: (forward, right, up) per face. Each face is the view of a 90-degree
# camera at the centre looking along `forward`, rows top to bottom, columns left to right.
CUBEMAP_FACES = (
    ("+X", (1, 0, 0), (0, -1, 0), (0, 0, 1)),
    ("-X", (-1, 0, 0), (0, 1, 0), (0, 0, 1)),
    ("+Y", (0, 1, 0), (1, 0, 0), (0, 0, 1)),
    ("-Y", (0, -1, 0), (-1, 0, 0), (0, 0, 1)),
    ("+Z", (0, 0, 1), (0, -1, 0), (-1, 0, 0)),
    ("-Z", (0, 0, -1), (0, -1, 0), (1, 0, 0)),
)


def project_samples(directions, values, weights, lmax):
    """Coefficients sum_i weights[i] * values[i] * Y(directions[i]).

    directions (N, 3) (normalised here), values (N,) or (N, C), weights (N,) (solid angle per
    sample in steradians, or 4 pi / N for uniform Monte Carlo). Returns (K,) or (K, C) float64,
    K = (lmax+1)^2. The basis matrix is built in blocks of ``samples_per_block(lmax)`` samples.
    """
    lmax = band_limit("lmax", lmax)
    directions = unit_vectors("directions", directions)
    values = finite_array("values", values)
    weights = finite_array("weights", weights)
    if directions.ndim != 2:
        raise ValueError(f"directions must have shape (N, 3), got {directions.shape}")
    count = directions.shape[0]
    if values.ndim not in (1, 2) or values.shape[0] != count:
        raise ValueError(f"values must have shape ({count},) or ({count}, C), got {values.shape}")
    if weights.shape != (count,):
        raise ValueError(f"weights must have shape ({count},), got {weights.shape}")
    weighted = (values.T * weights).T
    coeffs = np.zeros((coeff_count(lmax),) + values.shape[1:])
    block = samples_per_block(lmax)
    for start in range(0, count, block):
        coeffs += evaluate(directions[start : start + block], lmax).T @ weighted[start : start + block]
    return coeffs


def samples_per_block(lmax):
    """Samples ``project_samples`` projects at a time: at most 16384, and a basis matrix of at most 64 MB."""
    return max(1, min(BLOCK_SAMPLES, BLOCK_BYTES // (8 * coeff_count(band_limit("lmax", lmax)))))


def equirect_directions(h, w):
    """Pixel-centre directions (h, w, 3) of Blender's equirect panorama (camera along +X, Z up).

    Column centre phi = pi (1 - 2 (j + 1/2) / w) measured from +X towards +Y (image centre +X,
    quarter width from the left +Y); row centre theta = pi (i + 1/2) / h from +Z (top row first).
    """
    theta = (np.arange(h) + 0.5) * np.pi / h
    phi = np.pi * (1.0 - 2.0 * (np.arange(w) + 0.5) / w)
    sin_theta = np.sin(theta)[:, None]
    return np.stack(
        np.broadcast_arrays(sin_theta * np.cos(phi), sin_theta * np.sin(phi), np.cos(theta)[:, None]), axis=-1
    )


def equirect_solid_angles(h, w):
    """Exact solid angle (h, w) of every equirect pixel: 2 pi / w * (cos theta_top - cos theta_bottom).

    Written as 2 sin(mid) sin(half width) so the polar rows do not cancel. Sums to 4 pi.
    """
    edges = np.pi * np.arange(h + 1) / h
    ring = 2.0 * np.sin(0.5 * (edges[1:] + edges[:-1])) * np.sin(0.5 * (edges[1:] - edges[:-1]))
    return np.repeat((2.0 * np.pi / w * ring)[:, None], w, axis=1)


def project_equirect(image, lmax):
    """Project an equirect panorama (H, W) or (H, W, C) in Blender's layout (rows top to bottom,
    as OpenEXR returns them) with exact pixel solid angles. Returns (K,) or (K, C)."""
    image = finite_array("image", image)
    if image.ndim not in (2, 3):
        raise ValueError(f"image must be (H, W) or (H, W, C), got shape {image.shape}")
    h, w = image.shape[:2]
    return project_samples(
        equirect_directions(h, w).reshape(-1, 3),
        image.reshape((h * w,) + image.shape[2:]),
        equirect_solid_angles(h, w).ravel(),
        lmax,
    )


def _face_coordinates(n):
    """Texel-centre coordinates on the [-1, 1] face: s grows to the right, t grows upwards."""
    centres = (2.0 * np.arange(n) + 1.0) / n - 1.0
    return np.meshgrid(centres, -centres)  # s[i, j], t[i, j] with row i top to bottom


def cubemap_directions(n):
    """Unit texel-centre directions (6, n, n, 3) in the order and orientation of CUBEMAP_FACES."""
    s, t = _face_coordinates(n)
    forward, right, up = (np.array([face[k] for face in CUBEMAP_FACES], dtype=np.float64) for k in (1, 2, 3))
    directions = forward[:, None, None] + s[..., None] * right[:, None, None] + t[..., None] * up[:, None, None]
    return directions / np.linalg.norm(directions, axis=-1, keepdims=True)


def cubemap_solid_angles(n):
    """Exact texel solid angle (n, n), identical on all six faces; the 6 n^2 texels sum to 4 pi.

    With A(x, y) = atan2(x y, sqrt(x^2 + y^2 + 1)) the texel [x0, x1] x [y0, y1] on the unit face
    subtends A(x0, y0) - A(x0, y1) - A(x1, y0) + A(x1, y1).
    """
    x, y = np.meshgrid(np.linspace(-1.0, 1.0, n + 1), np.linspace(-1.0, 1.0, n + 1))
    corner = np.arctan2(x * y, np.sqrt(x * x + y * y + 1.0))
    return np.diff(np.diff(corner, axis=0), axis=1)


def cubemap_solid_angles_approx(n):
    """Small-texel approximation (n, n) from the seed, for comparison only:
    4 / (X^2 + Y^2 + Z^2)^(3/2) times the texel area 1/n^2 in [0, 1] texture units."""
    s, t = _face_coordinates(n)
    return 4.0 / (s * s + t * t + 1.0) ** 1.5 / n**2


def project_cubemap(faces, lmax):
    """Project a cube map (6, n, n) or (6, n, n, C) in the layout of CUBEMAP_FACES with exact
    texel solid angles. Returns (K,) or (K, C)."""
    faces = finite_array("faces", faces)
    n = faces.shape[1] if faces.ndim >= 2 else 0
    if faces.ndim not in (3, 4) or faces.shape[:3] != (6, n, n):
        raise ValueError(f"faces must be (6, n, n) or (6, n, n, C), got shape {faces.shape}")
    return project_samples(
        cubemap_directions(n).reshape(-1, 3),
        faces.reshape((6 * n * n,) + faces.shape[3:]),
        np.broadcast_to(cubemap_solid_angles(n), (6, n, n)).ravel(),
        lmax,
    )
