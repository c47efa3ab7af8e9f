"""Auto's visibility refinement for the on-the-fly lamps, bpy-free (docs/quality.md, "Shadow-visibility
refinement" and "Shadow edges"): ``VisibilityNodes`` tries refinements at the check probes against their own
shadow rays, and keeps every node's shadow rays it cast, so that one ``AutoPlan.decide`` casts no node twice;
once the grid is cast everywhere, ``sharpen`` refines it again at the nodes by shadow edges alone, judged at
many points' shadow rays.
"""

import numpy as np

from . import surface_error, visibility_grid
from .preview_atlas import AtlasLayout
from .quality import VISIBILITY_NODES_MAX, refinement_candidates

__all__ = ["EDGE_POINTS", "EDGE_NORMALS", "COARSE_TO_FINE", "VisibilityNodes"]

EDGE_POINTS = 1024  # points drawn in the box to judge the shadow edges: shadow rays only, no render
EDGE_NORMALS = 4  # random normals per such point
COARSE_TO_FINE = 4  # from this refinement on, the grid kept is cast coarse to fine (``everywhere``)


class VisibilityNodes:
    """The shadow rays one ``AutoPlan.decide`` cast at visibility-grid nodes for the check view's ``lamps``:
    per refinement, (field (lamps, probes, K) visibility, cast (same shape) bool); nodes not cast read 1.

    ``node_visibility(probes, nodes, refinement, rows)`` (``Bake.visibility_at_nodes``) casts the rays:
    the visibility (rows, m) of the lamps ``rows`` (rows of ``lamps``) at nodes ``nodes`` of the blocks of
    probes ``probes``.
    """

    def __init__(self, lamps):
        self.lamps = list(lamps)
        self._blocks = {}

    def choose(self, volume, view, rows, node_visibility, target):
        """(``volume`` with its on-the-fly lamps' visibility grid at the cheapest refinement of
        ``quality.refinement_candidates`` (one k for every axis) whose interpolated visibility adds an RMS
        surface error of at most ``target`` at the check probes of ``view``, against the check probes' own
        shadow rays (``surface_error.visibility_errors``), else the candidate with the least; the report's
        ``visibility`` section). ``rows`` are ``volume.lamps`` as rows of ``lamps``. A trial casts shadow
        rays at the blocks around the check points only, and so does the volume returned: its other nodes
        read 1 until ``everywhere`` casts them, for the grid the bake keeps only. No renders."""
        checks, lamps = view.checks, volume.lamps
        total, resolution = int(np.prod(volume.resolution)), volume.resolution
        rows = np.asarray(rows, dtype=np.int64)
        exact = checks.visibility[rows]
        grid = volume.grid_coordinates(checks.points)
        own = volume.visibility_refinement
        if own not in self._blocks:  # the volume's own grid: the probes' own rays under Auto's working settings
            field, cast = self._field(own, total)
            field[rows] = visibility_grid.blocks_from_fine(volume.lamp_visibility, own).reshape(len(lamps), total, -1)
            cast[rows] = True

        trials = []
        candidates, budget_capped = refinement_candidates(resolution)
        normals = view.normals
        points = np.broadcast_to(checks.points[:, None, :], normals.shape)
        read = {}  # per refinement, the nodes the check points read
        for refinement in candidates:
            read[refinement] = visibility_grid.read_nodes(grid, resolution, refinement)
            seen = self.with_nodes(volume, rows, refinement, *read[refinement], node_visibility).visibility_at(
                points, normals)  # as irradiance reads it
            errors = surface_error.visibility_errors(lamps, seen, exact, checks.points, view.normals, view.truth)
            trials.append({"refinement": list(refinement), **_error_statistics(errors),
                           "nodes_per_lamp": total * int(np.prod(refinement))})
            if trials[-1]["rms"] <= target:
                break
        met = trials[-1]["rms"] <= target
        chosen = trials[-1] if met else min(trials, key=lambda trial: trial["rms"])
        refinement = tuple(chosen["refinement"])
        kept = self.with_nodes(volume, rows, refinement, *read[refinement], node_visibility)
        section = {"lamps": [lamp.name for lamp in lamps], "target_rms": target, "chosen": list(refinement),
                   "met": met, "budget_capped": budget_capped, "trials": trials}
        return kept.replace(settings=dict(kept.settings, visibility_refinement=list(refinement))), section

    def with_nodes(self, volume, rows, refinement, probes, nodes, node_visibility):
        """``volume`` (its lamps the rows ``rows`` of ``lamps``) at visibility ``refinement``, with the nodes
        ``nodes`` of probes ``probes``' blocks cast by ``node_visibility`` unless cast before; nodes never
        cast read 1."""
        field = self._cast(volume, rows, refinement, probes, nodes, node_visibility)[0][rows]
        return self._with_field(volume, refinement, field)

    def _cast(self, volume, rows, refinement, probes, nodes, node_visibility):
        """The entry (field, cast) of ``refinement`` on ``volume``'s grid with the nodes ``nodes`` of probes
        ``probes``' blocks cast by ``node_visibility`` for the lamps ``rows``, those not cast before."""
        field, cast = self._field(refinement, int(np.prod(volume.resolution)))
        needed = ~np.all(cast[rows[:, None], probes, nodes], axis=0)
        if np.any(needed):
            probes, nodes = probes[needed], nodes[needed]
            field[rows[:, None], probes, nodes] = np.asarray(node_visibility(probes, nodes, refinement, rows))
            cast[rows[:, None], probes, nodes] = True
        return field, cast

    @staticmethod
    def _with_field(volume, refinement, blocks):
        """``volume`` with the visibility grid of ``refinement`` whose blocks are ``blocks`` (lamps, probes, K)."""
        fine = visibility_grid.fine_from_blocks(blocks.reshape((len(blocks),) + volume.resolution + (-1,)), refinement)
        return volume.replace(lamp_visibility=fine, visibility_refinement=refinement)

    @staticmethod
    def _filled_blocks(volume, finer):
        """``volume``'s visibility grid read (``visibility_grid.refined_field``) at every node of the grid of
        refinement ``finer``, as blocks (lamps, probes, K): what a finer grid holds where it casts nothing."""
        resolution = volume.resolution
        field = visibility_grid.refined_field(volume.lamp_visibility, resolution, volume.visibility_refinement, finer)
        return visibility_grid.blocks_from_fine(field, finer).reshape(len(field), int(np.prod(resolution)), -1)

    def rows(self, volume):
        """``volume.lamps`` as rows of ``lamps`` (int64)."""
        return np.array([next(row for row, lamp in enumerate(self.lamps) if lamp is kept_lamp)
                         for kept_lamp in volume.lamps], dtype=np.int64)

    def sharpen(self, volume, node_visibility, points, normals, exact, target, cells=None):
        """``volume`` (cast everywhere) with its visibility grid refined twice over, and again, while the
        visibility part of the surface error (``surface_error.visibility_errors``, against the volume's own
        irradiance with ``exact`` visibility) at ``points`` (n, 3) facing ``normals`` (n, M, 3) has an RMS
        above ``target``; ``exact`` (len(volume.lamps), n) is the points' own shadow rays. A finer grid casts
        the nodes in the coarser one's node cells that a shadow edge crosses (``visibility_grid.edge_cells``),
        at most VISIBILITY_NODES_MAX per lamp, and reads every other node from the coarser grid, which is
        exact where the visibility is uniform or a straight ramp. The level
        with the least RMS is kept: a finer grid is read on the surface's open side, up to a node spacing
        away, so a level may read worse than a coarser one. ``cells`` are ``volume``'s edge cells when the
        caller has them. Returns (volume, the report's ``edges``)."""
        rows, resolution = self.rows(volume), volume.resolution
        # The SH and the points' own rays are the same at every level: only the grid's read changes.
        reference = surface_error.check_irradiance(volume.sample(points), volume.lamps, exact, points, normals)

        def point_errors(trial):  # the visibility part of the surface error at the points
            seen = trial.visibility_at(np.broadcast_to(points[:, None], normals.shape), normals)
            return _error_statistics(surface_error.visibility_errors(trial.lamps, seen, exact, points, normals,
                                                                     reference))

        levels = [dict(point_errors(volume), nodes_cast=0, refinement=list(volume.visibility_refinement))]
        best, stopped = (levels[0]["rms"], volume), "met"
        while levels[-1]["rms"] > target:
            coarse = tuple(volume.visibility_refinement)
            finer = tuple(2 * k for k in coarse)
            if max(finer) > visibility_grid.MAX_REFINEMENT or not self._fits_atlas(resolution, finer, len(rows)):
                stopped = "finest"
                break
            if cells is None:
                cells = visibility_grid.edge_cells(volume.lamp_visibility)
            probes, nodes = visibility_grid.nodes_in_cells(cells, resolution, coarse, finer)
            if not len(probes) or len(probes) > VISIBILITY_NODES_MAX:
                stopped = "budget" if len(probes) else "no edge"
                break
            blocks = self._filled_blocks(volume, finer)
            blocks[:, probes, nodes] = np.asarray(node_visibility(probes, nodes, finer, rows))
            volume = self._with_field(volume, finer, blocks)
            cells = None  # the next level's, from this one's grid
            levels.append(dict(point_errors(volume), nodes_cast=len(probes), refinement=list(finer)))
            best = min(best, (levels[-1]["rms"], volume), key=lambda entry: entry[0])
        volume = best[1]
        refinement = list(volume.visibility_refinement)
        section = {"points": len(points), "normals_per_point": normals.shape[1], "target_rms": target,
                   "levels": levels, "chosen": refinement, "stopped": stopped}
        return volume.replace(settings=dict(volume.settings, visibility_refinement=refinement)), section

    @staticmethod
    def _fits_atlas(resolution, refinement, lamps):
        """Whether the preview's visibility atlas of ``lamps`` lamps on that grid fits a GPU texture."""
        return AtlasLayout(visibility_grid.fine_resolution(resolution, refinement), 0, False, lamps).fits

    def _field(self, refinement, probes):
        """The entry for ``refinement`` on a grid of ``probes`` probes, made on first use."""
        shape = (len(self.lamps), probes, int(np.prod(refinement)))
        return self._blocks.setdefault(refinement, (np.ones(shape), np.zeros(shape, bool)))

    def everywhere(self, volume, node_visibility):
        """``volume``, the one ``decide`` kept, with its on-the-fly lamps' visibility at every node of its
        refinement (``choose`` casts the nodes its check points read only, so a grid Auto refines again
        costs no more shadow rays than those). From refinement ``COARSE_TO_FINE`` on, the grid of half the
        refinement is cast at every node, and the finer grid only in its node cells whose corners differ for
        some lamp (``visibility_grid.uneven_cells``); every other node reads the coarser grid, the one value
        of its cell's corners. What that misses is a shadow no node of the coarser grid sees (docs/quality.md)."""
        refinement = tuple(volume.visibility_refinement)
        if not volume.lamps or refinement not in self._blocks:
            return volume  # no refinement chosen: the probes' own rays, cast at every probe
        rows, resolution = self.rows(volume), volume.resolution
        probes = np.arange(int(np.prod(resolution)))
        if min(refinement) < COARSE_TO_FINE:
            return self.with_nodes(volume, rows, refinement, *visibility_grid.block_nodes(probes, refinement),
                                   node_visibility)
        coarse = tuple(k // 2 for k in refinement)
        base = self.with_nodes(volume, rows, coarse, *visibility_grid.block_nodes(probes, coarse), node_visibility)
        finer = visibility_grid.nodes_in_cells(visibility_grid.uneven_cells(base.lamp_visibility), resolution, coarse,
                                               refinement)
        field, cast = self._cast(volume, rows, refinement, *finer, node_visibility)
        return self._with_field(volume, refinement,
                                np.where(cast[rows], field[rows], self._filled_blocks(base, refinement)))


def _error_statistics(errors):
    """RMS, p90 and max of relative surface errors: the RMS decides (a shadow edge touches few points), the
    others are reported."""
    return {"rms": float(np.sqrt(np.mean(errors**2))), "p90": float(np.percentile(errors, 90)),
            "max": float(errors.max())}
