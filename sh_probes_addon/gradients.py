"""Spatial gradients of probe SH coefficients (Annen et al. 2004), bpy-free.

``analytic_gradient`` differentiates one capture using its per-direction hit distance (and surface
normal); ``finite_difference_gradient`` combines two shifted captures. Derivation, assumptions and
the grazing clamp: docs/gradients.md. Gradients follow docs/conventions.md: shape (3, K, C),
``grad[a, k, c] = d coeff[k, c] / d x_a`` in radiance per metre.
"""

import numpy as np

from .sh import evaluate, evaluate_gradient
from .sh._validate import band_limit, finite_array, unit_vectors

__all__ = ["DEFAULT_GRAZING_COSINE", "analytic_gradient", "finite_difference_gradient"]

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

    basis = evaluate(w, lmax)  # (..., P, K)
    surface_gradient = evaluate_gradient(w, lmax)  # (..., P, K, 3)
    direction_part = -np.einsum("...pka,...pc->...akc", surface_gradient, weighted_radiance, optimize=True)
    solid_angle_part = np.einsum("...pk,...pa,...pc->...akc", basis, solid_angle_term, weighted_radiance,
                                 optimize=True)
    return direction_part + solid_angle_part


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
