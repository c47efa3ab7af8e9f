"""The shadow-visibility grid of on-the-fly lamps, bpy-free: a lattice finer than the SH grid (docs/lamps.md).

A volume of ``resolution`` (nx, ny, nz) probes with ``refinement`` (kx, ky, kz) stores each on-the-fly
lamp's visibility on a grid of (kx nx, ky ny, kz nz) nodes over the same box, laid out as the probes are:
node v along an axis of m = k n nodes sits at local s * (-1 + (2v + 1) / m), a cell centre. A probe's
cell thus holds k^3 nodes (its "block"), and v = k u + (k - 1) / 2 in terms of probe grid coordinates u.
Refinement 1 is the SH grid itself. Shadow rays are cheap next to a capture, so a sharper shadow edge costs
rays, not renders; the SH stays on its grid.

Node (k i + a, k j + b, k l + c) belongs to probe (i, j, l), entry (a ky + b) kz + c of its block, so
parts, checkpoints and files carry the visibility probe by probe.

A node inside geometry would read 0 and darken the lit surface next to it, so a node whose survey rays
(``SURVEY_DIRECTIONS``) mostly hit back faces moves out past the nearest enclosing surface, by at most one
node spacing (``node_relocations``), as probes are relocated (``validity.relocation_offsets``).

A point on the face of a solid thinner than a node spacing (a shelf) has nodes on both sides of the solid in
its trilinear cell, lit ones in front and shadowed ones behind, and would read their blend. So a finer grid
is read on the surface's open side (``open_side_coordinates``): a face along a grid plane reads the node
layer in front of it alone. The probes' own grid (refinement 1) is read at the point itself, as before the
finer grid existed (``reads_open_side``).

A grid of twice the refinement can be cast at shadow edges only (``edge_cells``, ``nodes_in_cells``) and
filled elsewhere from the coarser grid (``refined_field``): Auto's edge grid (docs/quality.md, "Shadow edges").
Auto casts its chosen grid the same way, in the coarser grid's cells whose corners differ at all
(``uneven_cells``), where the fill would not be exact.
"""

import math

import numpy as np

from .validity import relocation_offsets

__all__ = ["MAX_REFINEMENT", "checked_refinement", "fine_resolution", "fine_from_grid", "grid_from_fine",
           "block_offsets", "block_nodes", "blocks_from_fine", "fine_from_blocks", "lattice_corners", "interpolate",
           "reads_open_side", "open_side_coordinates", "read_nodes",
           "EDGE_BEND", "bent_nodes", "edge_cells", "uneven_cells", "nodes_in_cells", "refined_field",
           "SURVEY_DIRECTIONS", "node_spacing", "node_relocations"]

MAX_REFINEMENT = 8  # nodes per probe cell and axis; 8 already casts 512 nodes' shadow rays per probe


def checked_refinement(refinement):
    """``refinement`` (an int for every axis, or three ints) as a tuple of three ints in [1, MAX_REFINEMENT];
    ValueError otherwise."""
    values = (refinement,) * 3 if isinstance(refinement, (int, np.integer)) else refinement
    try:
        values = tuple(values)
        valid = len(values) == 3 and not any(
            isinstance(k, bool) or int(k) != k or not 1 <= k <= MAX_REFINEMENT for k in values)
    except (TypeError, ValueError):
        valid = False
    if not valid:
        raise ValueError(f"visibility refinement must be one or three integers from 1 to {MAX_REFINEMENT}, "
                         f"got {refinement!r}")
    return tuple(int(k) for k in values)


def fine_resolution(resolution, refinement):
    """Nodes (kx nx, ky ny, kz nz) of the visibility grid."""
    return tuple(int(n) * int(k) for n, k in zip(resolution, checked_refinement(refinement)))


def fine_from_grid(grid, refinement):
    """Visibility-grid coordinates (..., 3) of probe grid coordinates ``grid`` (..., 3): v = k u + (k - 1) / 2."""
    k = np.asarray(checked_refinement(refinement), dtype=np.float64)
    return k * np.asarray(grid, dtype=np.float64) + 0.5 * (k - 1.0)


def grid_from_fine(fine, refinement):
    """Probe grid coordinates (..., 3) of visibility-grid coordinates ``fine`` (..., 3): the inverse of
    ``fine_from_grid``, u = (v + 1/2) / k - 1/2."""
    k = np.asarray(checked_refinement(refinement), dtype=np.float64)
    return (np.asarray(fine, dtype=np.float64) + 0.5) / k - 0.5


def block_offsets(refinement):
    """(kx ky kz, 3) float64: the nodes of a probe's block in probe grid units from the probe itself,
    ((a + 1/2) / k - 1/2 per axis), in block order: probe 0's block."""
    nodes = np.moveaxis(np.indices(checked_refinement(refinement), dtype=np.float64), 0, -1).reshape(-1, 3)
    return grid_from_fine(nodes, refinement)


def block_nodes(probes, refinement):
    """Every node of the blocks of probes ``probes`` (n,) as (probes (n K,), nodes (n K,)) pairs, probe by
    probe in block order: a node as its probe's flat number and its number in ``block_offsets``."""
    count = int(np.prod(checked_refinement(refinement)))
    probes = np.asarray(probes, dtype=np.int64)
    return np.repeat(probes, count), np.tile(np.arange(count), len(probes))


def blocks_from_fine(field, refinement):
    """A visibility grid ``field`` (F, kx nx, ky ny, kz nz) as blocks (F, nx, ny, nz, kx ky kz)."""
    kx, ky, kz = checked_refinement(refinement)
    field = np.asarray(field)
    count, mx, my, mz = field.shape
    split = field.reshape(count, mx // kx, kx, my // ky, ky, mz // kz, kz)
    return split.transpose(0, 1, 3, 5, 2, 4, 6).reshape(count, mx // kx, my // ky, mz // kz, kx * ky * kz)


def fine_from_blocks(blocks, refinement):
    """Blocks (F, nx, ny, nz, kx ky kz) as the visibility grid (F, kx nx, ky ny, kz nz); inverse of
    ``blocks_from_fine``."""
    kx, ky, kz = checked_refinement(refinement)
    blocks = np.asarray(blocks)
    count, nx, ny, nz = blocks.shape[:4]
    split = blocks.reshape(count, nx, ny, nz, kx, ky, kz)
    return split.transpose(0, 1, 4, 2, 5, 3, 6).reshape(count, nx * kx, ny * ky, nz * kz)


def lattice_corners(grid, resolution):
    """The 8 trilinear corners of lattice coordinates ``grid`` (N, 3) on a lattice of ``resolution``
    nodes, clamped to the outer nodes: yields (index (N, 3) int, weight (N,)). Along an axis of one node
    both corners are node 0 and the second has weight 0."""
    last = np.asarray(resolution) - 1
    clamped = np.clip(grid, 0.0, last)
    low = np.minimum(np.floor(clamped), np.maximum(last - 1, 0)).astype(np.int64)
    high = np.minimum(low + 1, last)
    fraction = clamped - low
    for corner in range(8):
        upper = np.array([(corner >> axis) & 1 for axis in range(3)], dtype=bool)
        index = np.where(upper, high, low)
        weight = np.prod(np.where(upper, fraction, 1.0 - fraction), axis=1)
        yield index, weight


def interpolate(field, grid):
    """Trilinear interpolation of scalars ``field`` (F, mx, my, mz) at lattice coordinates ``grid`` (N, 3),
    clamped to the outer nodes: (F, N) float64."""
    field = np.asarray(field)
    flat = field.reshape(len(field), -1)
    result = np.zeros((len(field), len(grid)))
    for index, weight in lattice_corners(grid, field.shape[1:]):
        result += weight * flat[:, np.ravel_multi_index(index.T, field.shape[1:])]
    return result


def reads_open_side(refinement):
    """Whether a visibility grid of ``refinement`` is read on the surface's open side: a finer grid's
    is, the probes' own grid (1, 1, 1) is read at the point itself (docs/lamps.md, "Visibility grid")."""
    return checked_refinement(refinement) != (1, 1, 1)


def open_side_coordinates(fine, fine_normals):
    """Visibility-grid coordinates (N, 3) at which to read points ``fine`` (N, 3) on surfaces with normals
    ``fine_normals`` (N, 3, in visibility-grid coordinates, nonzero) so the read lies on the open side:
    along each axis the point moves towards the next node layer the normal points at (ceil v_a where
    n_a > 0, floor v_a where n_a < 0) by w = |n_a| / max |n|: all the way along the normal's dominant
    axis, not at all along a tangent one. A face along a grid plane then reads the first node layer in
    front of it alone, never the layer behind it (across a thin solid, in its shadow)."""
    fine = np.asarray(fine, dtype=np.float64)
    fine_normals = np.asarray(fine_normals, dtype=np.float64)
    weight = np.abs(fine_normals) / np.max(np.abs(fine_normals), axis=-1, keepdims=True)
    layer = np.where(fine_normals > 0.0, np.ceil(fine), np.floor(fine))
    return fine + weight * (layer - fine)


def read_nodes(grid, resolution, refinement):
    """The visibility-grid nodes an interpolation at probe grid coordinates ``grid`` (n, 3) reads on the grid
    of ``refinement``, at any surface normal: the trilinear corners of each point's node cell, since a read
    on the open side (``open_side_coordinates``) stays inside that cell. Returns (probes (m,), nodes (m,)),
    each node once, as its probe's flat number and its number in that probe's block (``block_offsets``)."""
    k = np.asarray(refinement)
    lattice = fine_resolution(resolution, k)
    corners = lattice_corners(fine_from_grid(grid, refinement), lattice)
    return _node_pairs(np.unique(np.concatenate([index for index, _ in corners]), axis=0), resolution, refinement)


def _node_pairs(indices, resolution, refinement):
    """Lattice indices (m, 3) of the grid of ``refinement`` as (probes (m,), nodes (m,)) pairs."""
    k = np.asarray(checked_refinement(refinement))
    return (np.ravel_multi_index((indices // k).T, tuple(int(n) for n in resolution)),
            np.ravel_multi_index((indices % k).T, tuple(int(n) for n in k)))


EDGE_BEND = 0.25  # a second difference of visibility above this marks a shadow edge: well above 16 rays' noise


def bent_nodes(field, bend=EDGE_BEND):
    """The nodes (mx, my, mz) bool of a visibility grid ``field`` (F, mx, my, mz) where some lamp's
    visibility bends by more than ``bend`` along an axis (|v[i-1] - 2 v[i] + v[i+1]|): a shadow edge the
    trilinear interpolation blurs. Both nodes on either side of a step bend (by at least the step, whatever
    lies beyond them), so every node cell a sharp edge crosses has a bent corner. A straight ramp (a
    penumbra wider than a node cell) does not bend, so a finer grid would not change its interpolation."""
    field = np.asarray(field, dtype=np.float64)
    bent = np.zeros(field.shape[1:], dtype=bool)
    for axis in range(3):
        if field.shape[1 + axis] >= 3:
            inner = [slice(None)] * 3
            inner[axis] = slice(1, -1)
            bent[tuple(inner)] |= np.any(np.abs(np.diff(field, n=2, axis=1 + axis)) > bend, axis=0)
    return bent


def _lattice_indices(resolution, refinement):
    """Every node of the grid of ``refinement`` as lattice indices (m, 3), in C order."""
    return np.moveaxis(np.indices(fine_resolution(resolution, refinement)), 0, -1).reshape(-1, 3)


def _coarse_coordinates(resolution, refinement, finer):
    """The lattice coordinates (m, 3) on the grid of ``refinement`` of every node of the grid of ``finer``."""
    return fine_from_grid(grid_from_fine(_lattice_indices(resolution, finer), finer), refinement)


def edge_cells(field, bend=EDGE_BEND):
    """The node cells (max(mx - 1, 1), ...) bool of a visibility grid ``field`` (F, mx, my, mz) that a
    shadow edge crosses: some lamp's corners there differ by more than ``bend`` and one of them bends
    (``bent_nodes``). A cell of a straight ramp does not count, nor one beside the edge, whose corners
    agree: interpolating the coarser grid is exact there."""
    field = np.asarray(field, dtype=np.float64)
    spread, bent = _cell_spread(field, bent_nodes(field, bend))
    return bent & np.any(spread > bend, axis=0)


def uneven_cells(field):
    """The node cells (as ``edge_cells``) of a visibility grid ``field`` whose corners differ at all for some
    lamp: every cell but those where interpolating the grid gives each finer node the corners' one value."""
    return np.any(_cell_spread(np.asarray(field, dtype=np.float64))[0] > 0.0, axis=0)


def _cell_spread(field, marked=None):
    """Per node cell of ``field`` (F, mx, my, mz): each lamp's largest minus smallest corner value
    (F, cells...), and whether a corner is ``marked`` (nodes (mx, my, mz) bool; None when not given)."""
    shape = field.shape[1:]
    cells = tuple(max(m - 1, 1) for m in shape)
    high = np.full((len(field),) + cells, -np.inf)
    low = np.full((len(field),) + cells, np.inf)
    any_marked = None if marked is None else np.zeros(cells, dtype=bool)
    for corner in np.ndindex(2, 2, 2):
        index = np.ix_(*(np.minimum(np.arange(c) + a, m - 1) for c, a, m in zip(cells, corner, shape)))
        values = field[(slice(None),) + index]
        high, low = np.maximum(high, values), np.minimum(low, values)
        if marked is not None:
            any_marked |= marked[index]
    return high - low, any_marked


def nodes_in_cells(cells, resolution, refinement, finer):
    """The nodes of the grid of refinement ``finer`` that lie in the node cells ``cells`` (``edge_cells``) of
    the grid of ``refinement`` (a node beyond the outer nodes in the outer cell, as it is read), as
    (probes, nodes) pairs as in ``read_nodes``."""
    coordinates = _coarse_coordinates(resolution, refinement, finer)
    low, _ = next(lattice_corners(coordinates, fine_resolution(resolution, refinement)))
    inside = np.asarray(cells)[tuple(low.T)]  # the low corner is the cell, clamped as the read is
    return _node_pairs(_lattice_indices(resolution, finer)[inside], resolution, finer)


def refined_field(field, resolution, refinement, finer):
    """A visibility grid ``field`` (F, ...) of ``refinement`` as the grid of ``finer`` (F, ...), each finer
    node read by trilinear interpolation of ``field``: the same visibility wherever ``field`` is uniform
    around it."""
    field = np.asarray(field, dtype=np.float64)
    values = interpolate(field, _coarse_coordinates(resolution, refinement, finer))
    return values.reshape((len(field),) + fine_resolution(resolution, finer))


def _spherical_fibonacci(count):
    """``count`` unit vectors spread evenly over the sphere (a spherical Fibonacci set), (count, 3)."""
    index = np.arange(count) + 0.5
    z = 1.0 - 2.0 * index / count
    phi = index * math.pi * (3.0 - math.sqrt(5.0))
    radius = np.sqrt(1.0 - z * z)
    return np.stack([radius * np.cos(phi), radius * np.sin(phi), z], axis=-1)


SURVEY_DIRECTIONS = _spherical_fibonacci(16)  # rays per node that tell inside geometry from free space


def node_spacing(world_from_grid, refinement):
    """The smallest world distance between neighbouring nodes of the visibility grid."""
    columns = np.linalg.norm(np.asarray(world_from_grid, dtype=np.float64)[:3, :3], axis=0)
    return float(np.min(columns / np.asarray(checked_refinement(refinement))))


def node_relocations(backfacing, distances, spacing, threshold):
    """World moves (N, 3) of nodes from their survey along ``SURVEY_DIRECTIONS``: ``backfacing`` (N, S)
    bool and first-hit ``distances`` (N, S) (inf for a miss). A node whose back-face fraction exceeds
    ``threshold`` (the bake's validity threshold) is inside geometry and moves along its nearest back-face
    hit just past that surface, when that is at most one node ``spacing`` away; every other node stays."""
    backfacing = np.asarray(backfacing, dtype=bool)
    inside = backfacing.mean(axis=1) > threshold
    # A node on a surface hits it at distance 0: count that as just past the node.
    distances = np.maximum(np.asarray(distances, dtype=np.float64), 1e-9 * spacing)
    offsets = relocation_offsets(SURVEY_DIRECTIONS, backfacing, distances, spacing, max_fraction=1.0)
    return np.where(inside[:, None], offsets, 0.0)
