"""Auto's rounds of a bake (``auto_plan.AutoPlan``, docs/quality.md): what ``blender.bake.Bake`` does more
when ``settings.quality`` is 'AUTO'. ``AutoRounds`` is a base of ``Bake`` and works on its state:

- ``auto_captures``: after a render batch's first pass, captures again at a finer resolution where the
  first is too coarse, and samples every group to the noise target;
- ``render_checks`` and ``bake_checks``: the check probes (``surface_error.CheckProbes``) at which Auto
  measures the error at surfaces once a grid is done, rendered in the step of its last render batch;
- ``refine_grid``: the volume Auto keeps (its on-the-fly lamps' visibility refinement chosen from shadow
  rays at the visibility grid's nodes, ``timed_visibility_at_nodes``, cast at every node for the last grid
  only, then sharpened at its shadow edges) and, while the surface error misses the tolerance, a finer
  grid laid out for the next steps.

They use Bake's public helpers only (``assemble``, ``lay_out``, ``allocate``, ``estimate_memory``,
``report_progress``, ``prepared_renderer``, ``shadowed``, ``ray_ids``, ``on_the_fly_rows``, ``visibility_at_nodes``,
``visibility_at_points``).
"""

import dataclasses
import time

import numpy as np

from .. import auto_plan, capture, grid_refinement, probe_batch, quality, sh, surface_error, validity

__all__ = ["AutoRounds"]


class AutoRounds:
    """Auto's steps of a ``Bake`` (its base class); see the module docstring."""

    rendered_checks = None  # render_checks' result from a grid's last render batch, until refine_grid

    def refine_grid(self):
        """Auto after a grid's last batch: its check probes, the volume it keeps (``kept``) and the surface
        error there; when its median or p90 misses its aim and ``grid_refinement.refined_grid`` allows a finer grid, a
        new AutoPlan for that grid and its batches laid out (True), else False. The checkpoint keeps the
        first grid's batches only (``step``), so a resume takes those up and refines again from them."""
        auto = self.auto
        checks = self.bake_checks(self.rendered_checks)
        self.rendered_checks = None
        volume = self.assemble()
        lamps_before, started = self.timer.seconds["lamps"], time.perf_counter()
        self.kept = auto.decide(volume, checks, self.timed_visibility_at_nodes)
        self.timer.add("auto", started)
        self.timer.seconds["auto"] -= self.timer.seconds["lamps"] - lamps_before  # its shadow rays count as lamps
        surface = auto.report["surface"]
        requested = auto.settings if not self.grid_rounds else self.grid_rounds[0]["settings"]
        self.grid_rounds.append({"settings": auto.settings, "resolution": list(auto.settings.resolution),
                                 "surface_median": surface["median"] if surface else None,
                                 "surface_p90": surface["p90"] if surface else None})
        refined = None
        if surface is not None and len(self.grid_rounds) <= grid_refinement.GRID_ROUNDS_MAX:
            valid = volume.probe_state != validity.INVALID
            refined = grid_refinement.refined_grid(
                auto.settings.resolution, surface, auto.settings.tolerance,
                grid_refinement.axis_disagreement(
                    volume.coefficients.astype(np.float64),
                    None if volume.gradients is None else volume.gradients.astype(np.float64),
                    volume.world_from_grid, valid),
                grid_refinement.GRID_PROBES_FACTOR * int(np.prod(requested.resolution)))
        if refined is None:
            self.kept = auto.visibility_everywhere(self.kept, self.timed_visibility_at_nodes)
            started = time.perf_counter()
            self.kept = auto.sharpen_visibility(self.kept, self.visibility_at_nodes, self.visibility_at_points)
            self.timer.add("lamps", started)
            auto.report_grid([{key: value for key, value in entry.items() if key != "settings"}
                              for entry in self.grid_rounds], requested.resolution)
            self.kept = self.kept.replace(metadata=dict(self.kept.metadata, auto=auto.report))
            return False
        resolution, capped, asked = refined
        self.grid_rounds[-1].update(capped_next=capped, refined_for=list(asked))
        self.auto = auto_plan.AutoPlan(dataclasses.replace(requested, resolution=resolution))
        self.auto.distant, self.auto.report["distant_light"] = auto.distant, auto.report["distant_light"]
        self.settings = self.auto.working_settings
        self.lay_out()
        self.allocate()
        self.memory = self.estimate_memory()  # the finer grid's arrays; the report gives the last grid's estimate
        missed = " and ".join(f"{statistic} {surface[statistic]:.3g}" for statistic in asked)
        self.report_progress(f"surface error ({missed}) above its aim: baking a "
                             f"{'x'.join(map(str, resolution))} grid; {self.memory.describe()}")
        return True

    def timed_visibility_at_nodes(self, probes, nodes, refinement, rows):
        """``Bake.visibility_at_nodes`` for Auto's choice of the visibility refinement, timed as the bake's lamps."""
        started = time.perf_counter()
        try:
            return self.visibility_at_nodes(probes, nodes, refinement, rows)
        finally:
            self.timer.add("lamps", started)

    def auto_captures(self, renderer, flat, positions, seed, survey, first, valid):
        """Auto's captures of a render batch after its first pass ``first``: [(probe numbers, layout,
        survey, (mean, copy_a, copy_b))]. When any valid probe's capture is too coarse
        (``AutoPlan.choose_capture``), every valid probe is captured again at the finer resolution, in
        renders sized for it by the memory budget, with their own geometry pass; every group is then
        sampled to the noise target (independent passes, seeds seed + 1, ...)."""
        layout, auto, settings = self.layout, self.auto, self.settings
        again, resolution, samples = auto.choose_capture(flat, first, layout.height, layout.width, layout.basis,
                                                         layout.solid_angles, valid, self.samples_per_copy)
        groups = []
        kept = np.flatnonzero(~again)
        if kept.size:
            captured = auto.sample_to_target(
                lambda count, number: renderer.radiance(positions[kept], seed + number, count),
                tuple(part[kept] for part in first), self.samples_per_copy, layout.solid_angles, layout.resolution)
            groups.append((kept, layout, survey.subset(~again), captured))
        if not np.any(again):
            return groups
        per_render = capture.probes_per_render(resolution, settings.probes_per_render, settings.memory_budget_mb)
        numbers = np.flatnonzero(again)
        with renderer.using_layout(probe_batch.CaptureLayout(self.capture_path, resolution, settings.lmax)) as fine:
            for part, start in enumerate(range(0, len(numbers), per_render)):
                chosen = numbers[start : start + per_render]
                part_seed = capture.render_seed(seed, 1 + part)
                fine_survey = renderer.survey(positions[chosen], part_seed)
                captured = auto.sample_to_target(
                    lambda count, number: renderer.radiance(positions[chosen], part_seed + number, count),
                    renderer.radiance(positions[chosen], part_seed, samples), samples, fine.solid_angles, resolution)
                auto.record_capture(flat[chosen], captured[1], captured[2], fine.height, fine.width, fine.basis)
                groups.append((chosen, fine, fine_survey, captured))
        return groups

    def _check_candidates(self, probes):
        """(probes, candidate points (CHECK_CANDIDATES, probes, 3)) of this grid's check probes: the
        count is surface_error.check_count of the grid unless ``probes`` is given; the points follow
        from the seed and the render-batch count alone."""
        settings = self.settings
        probes = surface_error.check_count(settings.resolution) if probes is None else probes
        rng = np.random.default_rng(capture.render_seed(settings.seed, len(self.render_batches)))
        return probes, surface_error.check_positions(self.world_from_grid, settings.resolution, probes, rng,
                                                     surface_error.CHECK_CANDIDATES)

    def render_checks(self, renderer, probes=None):
        """Render Auto's check probes with ``renderer`` (a prepared CaptureRenderer, the last render batch's
        when it comes from there, so the scene is not synchronised again): up to ``probes``
        (surface_error.check_count of the grid unless given), one random point per stratum of a
        multi-jittered partition of the box at least the surface margin from geometry (the geometry
        pass's nearest hit; surface_error.choose_checks), captured at the finest capture resolution the
        bake chose and sampled to CHECK_NOISE_SHARE of its noise target. Returns (positions, layout, survey,
        captured) for ``bake_checks``; positions is empty when none fits."""
        settings, auto = self.settings, self.auto
        probes, candidates = self._check_candidates(probes)
        candidates = candidates.reshape(-1, 3)
        seed = capture.render_seed(settings.seed, len(self.render_batches) + 1)
        resolution = max([record["resolution"] for record in auto.captures if record["again"]],
                         default=settings.capture_resolution)
        layout = probe_batch.CaptureLayout(self.capture_path, resolution, settings.lmax)
        margin = surface_error.surface_margin(self.world_from_grid, settings.resolution)
        with renderer.using_layout(layout):
            survey = renderer.survey(candidates, seed)
            clear = (survey.distances.min(axis=1) >= margin) & ~validity.invalid_mask(
                survey.backface_fraction, settings.validity_threshold)
            chosen = surface_error.choose_checks(clear.reshape(surface_error.CHECK_CANDIDATES, -1), probes)
            positions = candidates[chosen]
            if not len(chosen):
                return positions, layout, None, None
            first = renderer.radiance(positions, seed, self.samples_per_copy)
            captured, _, _ = quality.sample_to_target(
                lambda count, number: renderer.radiance(positions, seed + number, count), first,
                self.samples_per_copy, layout.solid_angles, surface_error.CHECK_NOISE_SHARE * auto.noise_target_l00,
                max(self.samples_per_copy, auto.max_rays() // resolution**2))
        return positions, layout, survey.subset(chosen), captured

    def bake_checks(self, rendered=None, probes=None):
        """Auto's check probes (surface_error.CheckProbes) from ``render_checks``' result ``rendered``
        (rendered here, in a step of their own, when None): projected, baked lamps added with their
        shadow rays as at any probe; the on-the-fly lamps' visibility there comes from shadow rays.
        A distant-light volume's are projected from the world, with nothing rendered. An empty set
        when none fits."""
        settings, auto = self.settings, self.auto
        if auto.distant is not None:  # nothing to render, nothing to keep clear of
            positions = self._check_candidates(probes)[1][0]
            coefficients, _ = auto.distant_light(positions, self.lamps, False)  # baked lamps included
            return surface_error.CheckProbes(positions, coefficients, np.ones((len(self.on_the_fly), len(positions))),
                                             np.zeros(len(positions)))
        if rendered is None:
            with self.prepared_renderer("sh_probes_check_") as renderer:
                rendered = self.render_checks(renderer, probes)
        positions, layout, survey, captured = rendered
        if not len(positions):
            return surface_error.CheckProbes(positions, np.zeros((0, sh.coeff_count(settings.lmax), 3)),
                                             np.zeros((len(self.on_the_fly), 0)), np.zeros(0))
        started = time.perf_counter()
        coefficients, noise, _ = probe_batch.project_captures(
            [(np.arange(len(positions)), layout, survey, captured)], len(positions), settings.lmax, False)
        halves = [capture.project(copy, layout.basis) for copy in captured[1:]]  # the capture's two copies
        self.timer.add("projection", started)
        started = time.perf_counter()
        visibility = self.shadowed(self.ray_ids("checks", np.arange(len(positions))), positions)
        coefficients, *halves = (probe_batch.add_baked_lamps(values, None, self.lamps, visibility, positions,
                                                             settings.lmax)[0] for values in [coefficients] + halves)
        self.timer.add("lamps", started)
        return surface_error.CheckProbes(positions, coefficients, visibility[self.on_the_fly_rows], noise,
                                         np.stack(halves))
