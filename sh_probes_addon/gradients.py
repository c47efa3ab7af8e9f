"""Spatial gradients of probe SH coefficients (Annen et al. 2004), bpy-free.

``analytic_gradient`` differentiates one capture using its per-direction hit distance (and surface
normal); ``finite_difference_gradient`` combines two shifted captures; ``neighbour_limited_gradients``
(the bake's neighbour step) keeps them from extrapolating across geometry, with ``limit_gradients``.
Derivation, assumptions, the grazing clamp and the limiter: docs/gradients.md. Gradients follow
docs/conventions.md: shape (3, K, C),
``grad[a, k, c] = d coeff[k, c] / d x_a`` in radiance per metre.
"""

import numpy as np

from . import validity
from .sh import evaluate, evaluate_gradient
from .sh.checks import band_limit, finite_array, unit_vectors

__all__ = ["DEFAULT_GRAZING_COSINE", "SLOPE_BOUND", "analytic_gradient", "finite_difference_gradient",
           "limit_gradients", "neighbour_limited_gradients"]

# Smallest |cos| between a hit surface's normal and the ray used in the foreshortening term: it
# bounds that term's tan(theta) at about 20, so noisy normals of surfaces seen edge-on cannot blow up.
DEFAULT_GRAZING_COSINE = 0.05


def analytic_gradient(directions, solid_angles, radiance, distances, normals, lmax,
                      grazing_cosine=DEFAULT_GRAZING_COSINE):
    """Gradient of projected SH coefficients with respect to the probe position, from one capture.

    Inputs describe the capture's samples (P of them); leading batch axes (probes) broadcast, so a
    tile layout shared by all probes can pass ``directions`` (P, 3) and ``solid_angles`` (P,) once:
      directions (..., P, 3): unit ray directions from the probe (normalised here);
      solid_angles (..., P): each sample's solid angle (sr), the projection weights;
      radiance (..., P, C): radiance seen along each ray;
      distances (..., P): hit distance in metres, > 0; ``inf`` for rays that leave the scene (world),
        which contribute nothing;
      normals (..., P, 3) or None: the hit surface's normal, either orientation (it is turned to face
        the probe); ignored, and may be zero, where the distance is inf. None assumes every surface
        faces the probe, which drops the foreshortening term.
      grazing_cosine: lower clamp on |n . w| in the foreshortening term (see DEFAULT_GRAZING_COSINE).
    Assumes diffuse surfaces (radiance independent of view direction) and ignores visibility changes.
    Returns (..., 3, K, C) float64, K = (lmax+1)^2.
    """
    lmax = band_limit("lmax", lmax)
    w = unit_vectors("directions", directions)
    weights = finite_array("solid_angles", solid_angles)
    radiance = finite_array("radiance", radiance)
    distances = np.asarray(distances, dtype=np.float64)
    if np.any(np.isnan(distances)) or np.any(distances <= 0.0):
        raise ValueError("distances must be > 0 (inf for rays that hit nothing), without NaN")
    if not 0.0 < grazing_cosine <= 1.0:
        raise ValueError(f"grazing_cosine must be in (0, 1], got {grazing_cosine}")

    # Solid angle per metre of distance: the 1/r every term carries; zero for rays to infinity.
    weight_per_metre = weights / distances
    weighted_radiance = weight_per_metre[..., None] * radiance  # (..., P, C)

    # The solid angle of a fixed surface element seen from a moving probe: 1/r^2 gives 2w/r, and
    # its foreshortening cos = -n.w gives (n - (n.w) w) / (r cos).
    solid_angle_term = 2.0 * w
    if normals is not None:
        n = finite_array("normals", normals)
        hit = np.isfinite(distances)
        n = np.where(hit[..., None], n, -w)  # rays to infinity carry no normal
        n = unit_vectors("normals", n)
        n_dot_w = np.sum(n * w, axis=-1)
        n = np.where(n_dot_w[..., None] > 0.0, -n, n)  # face the probe: n . w <= 0
        n_dot_w = -np.abs(n_dot_w)
        cosine = np.maximum(-n_dot_w, grazing_cosine)
        solid_angle_term = solid_angle_term + (n - n_dot_w[..., None] * w) / cosine[..., None]

    # Both parts as batched matrix products over the samples P (einsum here does not reach BLAS, and
    # an order-16 bake spent most of its projection time in it); shapes stay (..., P, K) or smaller
    # per probe, since a shared tile layout's basis is not copied per probe.
    basis = evaluate(w, lmax)  # (..., P, K)
    surface_gradient = evaluate_gradient(w, lmax)  # (..., P, K, 3)
    count, colours = basis.shape[-1], weighted_radiance.shape[-1]
    along_surface = np.swapaxes(surface_gradient.reshape(surface_gradient.shape[:-2] + (3 * count,)), -1, -2)
    direction_part = -np.matmul(along_surface, weighted_radiance)  # (..., K*3, C)
    direction_part = direction_part.reshape(direction_part.shape[:-2] + (count, 3, colours))
    terms = solid_angle_term[..., :, None] * weighted_radiance[..., None, :]  # (..., P, 3, C)
    solid_angle_part = np.matmul(np.swapaxes(basis, -1, -2), terms.reshape(terms.shape[:-2] + (3 * colours,)))
    solid_angle_part = solid_angle_part.reshape(solid_angle_part.shape[:-1] + (3, colours))  # (..., K, 3, C)
    return np.swapaxes(direction_part + solid_angle_part, -3, -2)


def finite_difference_gradient(plus, minus, step):
    """Central difference (c(x + h e_a) - c(x - h e_a)) / 2h per axis.

    ``plus`` and ``minus`` are (..., 3, K, C): the coefficients captured with the probe moved by +h
    and -h along world axis a = 0, 1, 2. ``step`` is h in metres (> 0). Returns (..., 3, K, C).
    """
    plus = finite_array("plus", plus)
    minus = finite_array("minus", minus)
    if plus.shape != minus.shape:
        raise ValueError(f"plus and minus must have the same shape, got {plus.shape} and {minus.shape}")
    if plus.ndim < 3 or plus.shape[-3] != 3:
        raise ValueError(f"plus and minus must be (..., 3, K, C), got shape {plus.shape}")
    step = float(finite_array("step", step))
    if step <= 0.0:
        raise ValueError(f"step must be > 0, got {step}")
    return (plus - minus) / (2.0 * step)


# The limiter's bound on a grid slope, in neighbour differences. Inside the lattice ProbeVolume.sample steps
# each corner's Taylor expansion half way to the point, at most half a cell; with 2 (the MC limiter's bound)
# that step cannot pass the neighbour's value and the blend between two probes stays monotone. Measured
# better than 1 (minmod) with half steps (docs/gradients.md).
SLOPE_BOUND = 2.0
CLIP_TOLERANCE = 1e-4  # of a probe's largest grid slope (per coefficient): see limit_gradients


def limit_gradients(coefficients, gradients, world_from_grid, usable=None, bound=SLOPE_BOUND):
    """Slope-limited gradients of a probe grid, per coefficient and grid axis (docs/gradients.md, "The neighbour step").

    coefficients (nx, ny, nz, K, C); gradients (nx, ny, nz, 3, K, C), d coefficient / d world position;
    world_from_grid (4, 4) or (3, 3): its linear part maps a grid step to world metres; usable
    (nx, ny, nz) bool or None (all): the probes whose values may bound a neighbour's slope.
    Along grid axis a the slope per cell is s = grad . (world_from_grid column a). It is clipped so that
    a step of 1 / bound cells towards each usable neighbour lands between the probe's value and that
    neighbour's: s lies between 0 and bound * (c_neighbour - c) for each side, with the sign of that
    difference. An extremum between two neighbours gets slope 0; a probe with no usable neighbour along
    an axis keeps its slope there. A field linear in position keeps its gradient exactly (s equals both
    differences). Returns float64 (nx, ny, nz, 3, K, C).
    """
    values = finite_array("coefficients", coefficients)
    slopes = finite_array("gradients", gradients)
    if values.ndim != 5 or slopes.shape != values.shape[:3] + (3,) + values.shape[3:]:
        raise ValueError(f"coefficients must be (nx, ny, nz, K, C) and gradients (nx, ny, nz, 3, K, C), got "
                         f"{values.shape} and {slopes.shape}")
    linear = finite_array("world_from_grid", world_from_grid)
    if linear.shape not in ((3, 3), (4, 4)):
        raise ValueError(f"world_from_grid must be (4, 4) or (3, 3), got {linear.shape}")
    linear = linear[:3, :3]
    usable = np.ones(values.shape[:3], dtype=bool) if usable is None else np.asarray(usable)
    if usable.dtype != bool or usable.shape != values.shape[:3]:
        raise ValueError(f"usable must be a bool array of shape {values.shape[:3]}, got {usable.dtype} {usable.shape}")
    if not bound > 0.0:
        raise ValueError(f"bound must be > 0, got {bound}")

    grid_slopes = np.einsum("ba,...bkc->...akc", linear, slopes)
    # Slopes past a bound by float32 rounding of the frame change count as within it: a second pass
    # (a merge of merges) then clips nothing and returns the same bits.
    tolerance = CLIP_TOLERANCE * np.max(np.abs(grid_slopes), axis=3)
    clipped = np.zeros(grid_slopes.shape, dtype=bool)
    for axis in range(3):
        low = np.full(values.shape, -np.inf)
        high = np.full(values.shape, np.inf)
        for side in (1, -1):
            has = np.roll(usable, -side, axis=axis)[..., None, None]
            edge = [slice(None)] * 3
            edge[axis] = slice(-1, None) if side == 1 else slice(0, 1)
            has[tuple(edge)] = False  # np.roll wraps around: the far face has no neighbour
            # A step towards the neighbour at -1 changes the value by -s / bound: the bounds flip sign.
            reach = side * bound * (np.roll(values, -side, axis=axis) - values)
            low = np.maximum(low, np.where(has, np.minimum(reach, 0.0), -np.inf))
            high = np.minimum(high, np.where(has, np.maximum(reach, 0.0), np.inf))
        slope = grid_slopes[:, :, :, axis]
        outside = (slope > high + tolerance) | (slope < low - tolerance)
        grid_slopes[:, :, :, axis] = np.where(outside, np.clip(slope, low, high), slope)
        clipped[:, :, :, axis] = outside
    limited = np.einsum("ab,...akc->...bkc", np.linalg.inv(linear), grid_slopes)
    return np.where(np.any(clipped, axis=3, keepdims=True), limited, slopes)  # unclipped: the exact input bits


def neighbour_limited_gradients(coefficients, gradients, world_from_grid, probe_state):
    """The bake's neighbour step for gradients, on a complete grid after dilation (partition.apply_neighbour_steps).

    Only a VALID probe's gradient was measured where the volume uses it: a RELOCATED probe was captured
    elsewhere, just off the surface it was moved out of (where the gradient is largest), and a DILATED or
    INVALID probe sits inside geometry. Their gradients become 0. Then ``limit_gradients`` bounds every
    slope by the neighbours that hold values (all but INVALID). Returns float64 (nx, ny, nz, 3, K, C).
    """
    state = np.asarray(probe_state)
    measured = (state == validity.VALID)[..., None, None, None]
    return limit_gradients(coefficients, np.where(measured, gradients, 0.0), world_from_grid,
                           usable=state != validity.INVALID)
