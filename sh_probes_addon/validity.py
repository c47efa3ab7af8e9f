"""Probe validity: back-face classification, relocation proposals and dilation, bpy-free.

A probe whose capture rays hit back faces too often sits inside geometry. The bake first tries to
move it out (``relocation_offsets``, then re-renders it), then fills the probes still invalid from
valid neighbours (``dilate``), and stores ``probe_states`` (ProbeVolume.probe_state: 0 valid,
1 relocated, 2 dilated, 3 invalid) and each relocated probe's move (ProbeVolume.relocation).

A relocated probe holds the light of the side it was moved to, so it lights only that side: its blend
weight at a point is scaled by ``side_factors``, which ramps from 0 on the plane through its grid position
(across the move) to 1 on the plane through its capture position (docs/accuracy.md, "Relocated probes").
"""

import numpy as np

from .sh.checks import finite_array, unit_vectors

__all__ = ["VALID", "RELOCATED", "DILATED", "INVALID", "PROBE_STATES", "SIDE_FACTOR_FLOOR", "invalid_mask", "dilate",
           "probe_states", "relocation_offsets", "side_planes", "side_factors"]

# The probe states stored in ProbeVolume.probe_state (uint8); their one definition.
VALID, RELOCATED, DILATED, INVALID = 0, 1, 2, 3
PROBE_STATES = {VALID: "valid", RELOCATED: "relocated", DILATED: "dilated", INVALID: "invalid"}
# The least side factor: behind its grid position a relocated probe keeps this share of its weight, so the
# weights never all vanish and a point where only relocated probes weigh reads their plain blend.
SIDE_FACTOR_FLOOR = 0.01


def invalid_mask(backface_fraction, threshold):
    """True where a probe's back-face hit fraction is over ``threshold`` (strictly), same shape as the input."""
    fraction = finite_array("backface_fraction", backface_fraction)
    threshold = float(finite_array("threshold", threshold))
    if not 0.0 <= threshold <= 1.0:
        raise ValueError(f"threshold must be in [0, 1], got {threshold}")
    return fraction > threshold


def _grid_offsets(radius):
    """Integer offsets (O, 3) with 0 < |offset| <= radius, and their lengths, sorted by length."""
    span = np.arange(-radius, radius + 1)
    offsets = np.stack(np.meshgrid(span, span, span, indexing="ij"), axis=-1).reshape(-1, 3)
    lengths = np.linalg.norm(offsets, axis=1)
    keep = (lengths > 0) & (lengths <= radius)
    order = np.argsort(lengths[keep], kind="stable")
    return offsets[keep][order], lengths[keep][order]


def dilate(coefficients, valid, radius, gradients=None):
    """Fill invalid probes from valid neighbours within ``radius`` grid steps.

    coefficients (nx, ny, nz, K, C); valid (nx, ny, nz) bool; radius: int >= 0, in grid steps
    (Euclidean, index space); gradients (nx, ny, nz, 3, K, C) or None.
    Each invalid probe searches radius 1, 2, ... up to ``radius`` and stops at the first search
    radius s that holds a valid probe; it becomes the average of all valid probes within distance s,
    weighted by 1 / distance^2. Only originally valid probes are sources, so values never spread
    further than ``radius``. Gradients, when given, are filled with the same weights.
    Invalid probes with no valid probe within ``radius`` keep their values (state 3, see probe_states).
    Returns (coefficients, gradients or None, filled_mask (nx, ny, nz) bool): new arrays in the
    input dtypes, computed in float64.
    """
    valid = np.asarray(valid)
    if valid.dtype != bool or valid.ndim != 3:
        raise ValueError(f"valid must be a 3-d bool array, got {valid.dtype} with shape {valid.shape}")
    values = finite_array("coefficients", coefficients)
    if values.shape[:3] != valid.shape or values.ndim != 5:
        raise ValueError(f"coefficients must be (nx, ny, nz, K, C) matching valid {valid.shape}, got {values.shape}")
    if isinstance(radius, bool) or int(radius) != radius or radius < 0:
        raise ValueError(f"radius must be a non-negative integer, got {radius!r}")
    radius = int(radius)
    fields = [values]
    if gradients is not None:
        slopes = finite_array("gradients", gradients)
        if slopes.shape != valid.shape + (3,) + values.shape[3:]:
            raise ValueError(f"gradients must be (nx, ny, nz, 3, K, C) = {valid.shape + (3,) + values.shape[3:]}, "
                             f"got {slopes.shape}")
        fields.append(slopes)

    shape = np.array(valid.shape)
    targets = np.argwhere(~valid)  # (M, 3)
    weight_sums = np.zeros(len(targets))
    sums = [np.zeros((len(targets),) + f.shape[3:]) for f in fields]
    filled = np.zeros(len(targets), dtype=bool)
    results = [f.copy() for f in fields]
    offsets, lengths = _grid_offsets(radius)
    start = 0
    for search_radius in range(1, radius + 1):
        stop = np.searchsorted(lengths, search_radius, side="right")
        for offset, length in zip(offsets[start:stop], lengths[start:stop]):
            source = targets + offset
            usable = np.all((source >= 0) & (source < shape), axis=1) & ~filled
            usable[usable] = valid[tuple(source[usable].T)]
            weight = 1.0 / length**2
            weight_sums[usable] += weight
            for total, field in zip(sums, fields):
                total[usable] += weight * field[tuple(source[usable].T)]
        start = stop
        done = ~filled & (weight_sums > 0)
        for result, total in zip(results, sums):
            result[tuple(targets[done].T)] = total[done] / weight_sums[done].reshape((-1,) + (1,) * (total.ndim - 1))
        filled |= done

    filled_mask = np.zeros(valid.shape, dtype=bool)
    filled_mask[tuple(targets[filled].T)] = True
    out_coefficients = results[0].astype(np.asarray(coefficients).dtype)
    out_gradients = results[1].astype(np.asarray(gradients).dtype) if gradients is not None else None
    return out_coefficients, out_gradients, filled_mask


def probe_states(valid, relocated=None, dilated=None):
    """uint8 states (nx, ny, nz): 0 valid, 1 relocated, 2 dilated, 3 invalid (unfilled).

    valid: final validity (after any relocation and re-render), bool (nx, ny, nz).
    relocated: probes that were moved and re-rendered (None: none); only counts where valid.
    dilated: ``dilate``'s filled_mask (None: none); only counts where not valid.
    """
    valid = np.asarray(valid, dtype=bool)
    relocated = np.zeros_like(valid) if relocated is None else np.asarray(relocated, dtype=bool)
    dilated = np.zeros_like(valid) if dilated is None else np.asarray(dilated, dtype=bool)
    if relocated.shape != valid.shape or dilated.shape != valid.shape:
        raise ValueError(f"relocated and dilated must match valid's shape {valid.shape}")
    states = np.where(valid, np.where(relocated, RELOCATED, VALID), np.where(dilated, DILATED, INVALID))
    return states.astype(np.uint8)


def relocation_offsets(directions, backface, distances, cell_size, max_fraction=0.5, margin_fraction=0.05):
    """Proposed world-space moves that take probes inside geometry out to free space.

    Per probe (leading axes ..., e.g. (nx, ny, nz)) and per capture ray (P of them):
      directions (P, 3) or (..., P, 3): ray directions (normalised here), world frame;
      backface (..., P) bool: the ray's first hit is a back face;
      distances (..., P): first-hit distance in metres (inf for misses; only back-face hits are read);
      cell_size: the smallest probe spacing in metres (scalar > 0).
    The probe moves along the direction of its nearest back-face hit, by that hit's distance plus
    ``margin_fraction * cell_size``: just past the closest surface that encloses it. A probe gets a
    zero offset when it has no back-face hit, or when that move would exceed
    ``max_fraction * cell_size`` (it stays put and is left to dilation).
    Returns offsets (..., 3) float64 in metres, to add to the probes' world positions.
    """
    w = unit_vectors("directions", directions)
    backface = np.asarray(backface, dtype=bool)
    distances = np.asarray(distances, dtype=np.float64)
    if np.any(np.isnan(distances)) or np.any(distances <= 0.0):
        raise ValueError("distances must be > 0 (inf for misses), without NaN")
    if backface.shape != distances.shape:
        raise ValueError(f"backface and distances must have the same shape, got {backface.shape} and {distances.shape}")
    cell_size = float(finite_array("cell_size", cell_size))
    if cell_size <= 0.0:
        raise ValueError(f"cell_size must be > 0, got {cell_size}")
    if not 0.0 < max_fraction or not 0.0 <= margin_fraction < max_fraction:
        raise ValueError("need max_fraction > 0 and 0 <= margin_fraction < max_fraction")

    back_distances = np.where(backface, distances, np.inf)
    nearest = np.argmin(back_distances, axis=-1)
    nearest_distance = np.take_along_axis(back_distances, nearest[..., None], axis=-1)[..., 0]
    nearest_direction = np.take_along_axis(np.broadcast_to(w, back_distances.shape + (3,)),
                                           nearest[..., None, None], axis=-2)[..., 0, :]
    move = nearest_distance + margin_fraction * cell_size
    reachable = np.isfinite(nearest_distance) & (move <= max_fraction * cell_size)
    return np.where(reachable[..., None], move[..., None] * nearest_direction, 0.0)


def side_planes(relocation, world_from_grid):
    """The planes of ``side_factors``: per probe a grid-space covector q (nx, ny, nz, 3) and an offset b
    (nx, ny, nz), float64, with side factor clamp(u . q - b, 0, 1) at grid coordinates u.

    relocation (nx, ny, nz, 3): each probe's world move d from its grid position to where it was captured
    (0 for a probe that was not moved); world_from_grid (4, 4). For a moved probe q = M^T d / |d|^2 (M the
    linear part of world_from_grid) and b = u_i . q, so u . q - b = (x - x_i) . d / |d|^2: 0 at its grid
    position, 1 at its capture position. An unmoved probe gets q = 0, b = -1: factor 1 everywhere.
    """
    moves = finite_array("relocation", relocation)
    if moves.ndim != 4 or moves.shape[-1] != 3:
        raise ValueError(f"relocation must be (nx, ny, nz, 3), got shape {moves.shape}")
    lengths = np.einsum("...a,...a->...", moves, moves)
    moved = lengths > 0.0
    linear = np.asarray(world_from_grid, dtype=np.float64)[:3, :3]
    covectors = np.where(moved[..., None], moves @ linear / np.where(moved, lengths, 1.0)[..., None], 0.0)
    grid = np.moveaxis(np.indices(moves.shape[:3], dtype=np.float64), 0, -1)
    offsets = np.where(moved, np.einsum("...a,...a->...", grid, covectors), -1.0)
    return covectors, offsets


def side_factors(grid, covectors, offsets):
    """The side factors max(SIDE_FACTOR_FLOOR, clamp(u . q - b, 0, 1)) (N,) of one corner probe per point at
    grid coordinates ``grid`` (N, 3), the corners' planes ``covectors`` (N, 3) and ``offsets`` (N,)."""
    along = np.einsum("na,na->n", grid, covectors) - offsets
    return np.maximum(SIDE_FACTOR_FLOOR, np.clip(along, 0.0, 1.0))
