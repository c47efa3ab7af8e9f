"""The bake's shadow rays (``ShadowRays``, a base of ``blender.bake.Bake``, working on its state): every
lamp's visibility at the probes, and the on-the-fly lamps' visibility grid at its nodes when it is finer
than the probes' (``visibility_grid``). A node inside geometry is moved out first, as probes are.
"""

import numpy as np

from .. import capture, validity, visibility_grid
from . import lamps as blender_lamps

__all__ = ["ShadowRays"]


class ShadowRays:
    """Shadow rays of a ``Bake`` (its base class); see the module docstring."""

    _occluders = None  # built on first use

    @property
    def stored_refinement(self):
        """The visibility grid's refinement: the settings', or (1, 1, 1) with no on-the-fly lamp to refine
        (so such a volume is written as format version 1, docs/file-format.md)."""
        return self.settings.visibility_refinement if self.on_the_fly else (1, 1, 1)

    @property
    def refined_visibility(self):
        """Whether on-the-fly lamps have their visibility cast at nodes of their own (refinement above 1)."""
        return self.stored_refinement != (1, 1, 1)

    @property
    def on_the_fly_rows(self):
        """The rows of ``shadowed``'s visibility that belong to the on-the-fly lamps, in ``on_the_fly``'s order."""
        return [row for row, lamp in enumerate(self.lamps) if lamp.mode == "ON_THE_FLY"]

    def node_visibility(self, flat, refinement):
        """The on-the-fly lamps' visibility (len(on_the_fly), n, kx ky kz) at the visibility-grid nodes of
        the blocks of probes ``flat`` (n,) for ``refinement`` (``visibility_at_nodes`` at every node)."""
        visibility = self.visibility_at_nodes(*visibility_grid.block_nodes(flat, refinement), refinement)
        return visibility.reshape(len(visibility), len(flat), int(np.prod(refinement)))

    def visibility_at_nodes(self, probes, nodes, refinement, rows=None):
        """The visibility (len(rows), m) of the on-the-fly lamps ``rows`` (numbers in ``on_the_fly``, all by
        default) at the visibility-grid nodes ``nodes`` (m,) (numbers in ``visibility_grid.block_offsets``)
        of the blocks of probes ``probes`` (m,) for ``refinement``, shadow rays hashed by node, so a node
        reads the same whatever else is cast with it. A node stands at its grid position (a relocated probe
        moves its capture, not the field's nodes) unless it is inside geometry, where it would read 0 and
        darken the lit surface next to it: then it moves out past the nearest enclosing surface
        (``visibility_grid.node_relocations``) and its rays are cast again from there. A ray from inside a
        closed solid first hits the solid's back face, so only the nodes where some shadow ray's first hit is
        a back face are surveyed (``Occluders.occluded``: with geometry in several BVHs, every node some lamp
        does not see fully), and only the lamps a node does not see fully read it moved."""
        lamps = self.on_the_fly if rows is None else [self.on_the_fly[row] for row in rows]
        probes, nodes = np.asarray(probes, dtype=np.int64), np.asarray(nodes, dtype=np.int64)
        if not lamps:
            return np.ones((0, len(probes)))
        offsets = visibility_grid.block_offsets(refinement)
        grid = capture.grid_indices(self.settings.resolution, probes) + offsets[nodes]
        positions = capture.grid_positions(self.world_from_grid, grid)
        node_ids = self.ray_ids("nodes", probes * len(offsets) + nodes)
        visibility, leaving = self._cast(lamps, positions, node_ids, "nodes", leaving=True)
        dark = visibility < 1.0
        surveyed = np.flatnonzero(leaving.any(axis=0))
        moves = self._node_moves(positions[surveyed], refinement)
        moving = np.any(moves != 0.0, axis=1)
        moved = surveyed[moving]
        if len(moved):
            again = self._cast(lamps, positions[moved] + moves[moving], node_ids[moved], "nodes")
            visibility[:, moved] = np.where(dark[:, moved], again, visibility[:, moved])
        return visibility

    def visibility_at_points(self, points, rows, margin):
        """(clear (n,) bool, visibility (len(rows), clear.sum())): which ``points`` (n, 3) lie outside solids
        and at least ``margin`` from geometry by their survey along ``visibility_grid.SURVEY_DIRECTIONS``,
        and the on-the-fly lamps ``rows``' visibility at those from shadow rays hashed apart from every
        probe's, check probe's and node's (Auto's shadow-edge points, ``AutoPlan.sharpen_visibility``)."""
        points = np.asarray(points, dtype=np.float64)
        distances, backfacing = self._survey(points, "point_survey")
        clear = (distances.min(axis=1) >= margin) & ~validity.invalid_mask(
            backfacing.mean(axis=1), self.settings.validity_threshold)
        ids = self.ray_ids("points", np.flatnonzero(clear))
        return clear, self._cast([self.on_the_fly[row] for row in rows], points[clear], ids, "points")

    def ray_ids(self, kind, numbers):
        """The shadow-ray pattern ids (``lamp_visibility``'s ``probe_ids``) of ``numbers`` (int (n,)) of one
        ``kind``, apart between kinds so that their ray patterns differ, T being the grid's probes:
        "probes" (probe numbers) from 0, "checks" (check probe numbers) from T, "nodes" (p K + n for node n
        of probe p's block of K) from 2 T, "points" (Auto's shadow-edge points) from (2 + 8^3) T."""
        total = int(np.prod(self.settings.resolution))
        start = {"probes": 0, "checks": total, "nodes": 2 * total,
                 "points": (2 + visibility_grid.MAX_REFINEMENT**3) * total}[kind]
        return start + np.asarray(numbers, dtype=np.int64)

    def shadowed(self, probe_ids, positions):
        """Every lamp's visibility (len(lamps), n) at ``positions`` (n, 3) from shadow rays hashed by
        ``probe_ids`` (n,)."""
        if not self.lamps:
            return np.ones((0, len(positions)))
        return self._cast(self.lamps, positions, probe_ids, "probes")

    def occluders(self):
        """The scene's shadow-casting geometry, built once and shared by every batch's rays."""
        if self._occluders is None:
            self._occluders = blender_lamps.Occluders(self.scene, self.depsgraph())
        return self._occluders

    def _node_moves(self, positions, refinement):
        """World moves (n, 3) that take nodes at ``positions`` out of geometry: a survey of
        ``visibility_grid.SURVEY_DIRECTIONS`` rays per node, to the geometry's far side."""
        if not self.occluders().instances:
            return np.zeros_like(positions)
        distances, backfacing = self._survey(positions, "node_survey")
        return visibility_grid.node_relocations(
            backfacing, distances, visibility_grid.node_spacing(self.world_from_grid, refinement),
            self.settings.validity_threshold)

    def _survey(self, positions, counter):
        """First hits (distances (n, S), inf for a miss; backfacing (n, S) bool) of the rays along
        ``visibility_grid.SURVEY_DIRECTIONS`` from ``positions`` (n, 3), counted in ``shadow_rays_cast[counter]``."""
        occluders, directions = self.occluders(), visibility_grid.SURVEY_DIRECTIONS
        shape = (len(positions), len(directions))
        if not occluders.instances:
            return np.full(shape, np.inf), np.zeros(shape, dtype=bool)
        origins = np.repeat(positions, len(directions), axis=0)
        distances, backfacing = occluders.first_hits(
            origins, np.tile(directions, (len(positions), 1)), np.repeat(occluders.reach(positions), len(directions)))
        self.shadow_rays_cast[counter] += len(origins)
        return distances.reshape(shape), backfacing.reshape(shape)

    def _cast(self, lamps, positions, ids, counter, leaving=False):
        """``lamps``' visibility (len(lamps), n) float64 at ``positions`` from shadow rays hashed by ``ids``,
        the rays counted in ``shadow_rays_cast[counter]``; with ``leaving``, also whether some ray of each
        point may leave a solid ((len(lamps), n) bool, ``lamp_visibility``)."""
        occluders = self.occluders()
        if occluders.instances:  # nothing to hit: no ray is cast
            self.shadow_rays_cast[counter] += blender_lamps.rays_per_point(lamps, self.settings.shadow_rays) * len(
                positions)
        cast = blender_lamps.lamp_visibility(
            self.scene, self.depsgraph(), lamps, positions, self.settings.shadow_rays, self.settings.seed,
            probe_ids=ids, occluders=occluders, leaving=leaving)
        if leaving:
            return np.asarray(cast[0], dtype=np.float64), cast[1]
        return np.asarray(cast, dtype=np.float64)
