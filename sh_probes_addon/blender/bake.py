"""The one bake: ``Bake`` (start / step / finish / cancel) and ``bake_volume``, which drives it.

Each ``step`` bakes one render batch (``partition.render_batches``): it applies the capture settings
through ``scene_state.SceneChanges``, renders (``capture_render.CaptureRenderer``) a geometry pass
(hit distance, normal, back faces) and the radiance capture of the batch's probes, moves probes out
of geometry where it can, renders the finite-difference shifts when asked, and restores the scene
before it returns, whatever happens. Between steps the scene is exactly the user's. The batch's
numerics (projection, gradients, baked lamps, windowing: ``probe_batch``) run per batch too, so memory
stays bounded by one batch; ``finish`` assembles the ProbeVolume, runs the neighbour steps (dilation)
of a single-machine bake and writes the report (``bake_report``). docs/capture.md describes the passes.

Under Auto quality the steps also run Auto's rounds (``bake_auto.AutoRounds``, a base of ``Bake``): finer
captures, check probes, finer grids.

Given a checkpoint folder, every finished batch's share of the arrays goes to disk (``checkpoint``)
before its progress line, and ``resume`` takes matching batches back instead of rendering them; the
peak memory is estimated (``memory``) before the first render. docs/reliability.md has both.
"""

import contextlib
import hashlib
import json
import os
import shutil
import tempfile
import time
import uuid

import bpy
import numpy as np

from .. import auto_plan, capture, memory, partition, probe_batch, sh, validity, visibility_grid
from ..checkpoint import Checkpoint, bake_manifest
from ..errors import BakeCancelled, BakeError, SHProbesError
from ..lamps import limit_on_the_fly
from ..volume import ProbeVolume, local_from_grid
from . import compat, emissive_meshes, osl_camera
from . import lamps as blender_lamps
from .bake_auto import AutoRounds
from .bake_report import bake_report
from .capture_render import LIGHT_PATH_SETTINGS, CaptureRenderer, render_view_layer
from .props import bake_settings_from_object
from .scene_state import SceneChanges, snapshot
from .shadow_rays import ShadowRays
from .world import distant_world

__all__ = ["Bake", "BakeResult", "bake_volume", "volume_transform"]

LAMP_RANKING_PROBES = 64  # probes, evenly spread, at which AUTO ranks the lamps it keeps on the fly
# A batch's visibility-node shadow rays get a progress line of their own from this many on (about a
# second at the 3-10 us a ray benchmarks/visibility_cost.py measures).
NODE_RAYS_WORTH_A_LINE = 200_000


class BakeResult:
    """A finished bake: ``volume`` (ProbeVolume) and ``report`` (JSON-ready dict, see Bake.report).
    Once the volume is written, ``remove_checkpoint()`` deletes the bake's checkpoint (if it had one)."""

    def __init__(self, volume, report, checkpoint=None):
        self.volume = volume
        self.report = report
        self.checkpoint = checkpoint

    def remove_checkpoint(self):
        if self.checkpoint is not None:
            self.checkpoint.remove()


class _Timer:
    def __init__(self):
        # "visibility": the on-the-fly lamps' shadow rays at the visibility grid's nodes (refinement above 1);
        # "auto": Auto's decisions after a grid's renders (AutoPlan.decide), its shadow rays not included
        self.seconds = {"sync": 0.0, "render": 0.0, "lamps": 0.0, "visibility": 0.0, "projection": 0.0,
                        "validity": 0.0, "auto": 0.0}

    def add(self, key, since):
        now = time.perf_counter()
        self.seconds[key] += now - since
        return now


class Bake(AutoRounds, ShadowRays):
    """One bake of ``volume_object`` in ``scene``; see the module docstring and the contracts.

    ``settings`` None reads them from the volume (``props.bake_settings_from_object``).
    ``progress(fraction, message)`` is called after every batch. ``capture_path`` forces 'TILED'
    (the OSL camera) or 'PANORAMA' (one equirect render per probe); None picks by device.
    ``checkpoint_folder`` keeps every finished render batch there (``checkpoint.Checkpoint``);
    ``resume`` takes up the batches of a matching checkpoint found there (a mismatched one raises
    BakeError unless ``discard_mismatch``). ``enforce_memory_budget`` refuses in ``start`` a bake
    whose one render batch is estimated over ``settings.memory_budget_mb`` (``memory``).
    """

    def __init__(self, scene, volume_object, settings=None, progress=None, capture_path=None,
                 checkpoint_folder=None, resume=False, discard_mismatch=False, enforce_memory_budget=False):
        self.scene = scene
        self.volume_object = volume_object
        self.settings = settings
        self.progress = progress
        self.requested_path = capture_path
        self.checkpoint_folder = checkpoint_folder
        self.resume = resume
        self.discard_mismatch = discard_mismatch
        self.enforce_memory_budget = enforce_memory_budget
        self.checkpoint = None
        self.resumed = []
        self.fraction = 0.0
        self.timer = _Timer()
        self.render_count = 0
        self.rendered_rays = 0
        self.non_finite_pixels = 0
        # From probes (and check probes), from visibility nodes, and the nodes' inside-geometry survey
        self.shadow_rays_cast = {"probes": 0, "nodes": 0, "node_survey": 0, "points": 0, "point_survey": 0}
        self.warnings = []
        self.emissive_meshes = []  # meshes standing as area lamps, hidden from the capture's camera rays
        self._batch_directory = None
        self._phase = "new"

    # Public API ----------------------------------------------------------------------------------

    def start(self):
        """Validate and lay the bake out; raises BakeError with the scene untouched."""
        if self._phase != "new":
            raise BakeError("this bake has already been started")
        self.started = time.perf_counter()
        if self.settings is None:
            self.settings = self._settings_from_object()
        settings = self.settings
        settings.validate()
        self.auto = auto_plan.AutoPlan(settings) if settings.quality == "AUTO" else None
        if self.auto is not None:  # Auto bakes its working settings and decides in finish()
            settings = self.settings = self.auto.working_settings
        if not hasattr(self.scene, "cycles"):
            raise BakeError("the Cycles add-on is not enabled, and the bake renders with Cycles")
        obj = self.volume_object
        if obj is None or obj.type != 'EMPTY':
            raise BakeError("the probe volume must be an Empty (add one with Add > SH Probe Volume)")
        self.view_layer = render_view_layer(self.scene)
        self.capture_path = osl_camera.choose_capture_path(self.scene, self.requested_path)
        self.lay_out()
        self.samples_per_copy = -(-settings.samples // capture.COPIES)
        if self.auto is not None:  # Auto's first pass; adaptive sampling adds what the noise target asks for
            self.samples_per_copy = self.auto.first_pass_samples(self.samples_per_copy)
        self.scene_hash = scene_content_hash(self.scene, self.depsgraph())
        self.light_paths = {name: _plain(getattr(self.scene.cycles, name)) for name in LIGHT_PATH_SETTINGS}
        self.capture_light_paths = capture.radiance_light_paths(self.light_paths)

        started = time.perf_counter()
        self.lamps = self._collect_lamps() if settings.include_lamps else []
        if settings.lamp_mode == "AUTO" and self.lamps:
            total = int(np.prod(settings.resolution))
            sampled = np.linspace(0, total - 1, min(total, LAMP_RANKING_PROBES)).astype(np.int64)
            self.lamps = limit_on_the_fly(self.lamps, capture.grid_positions(
                self.world_from_grid, capture.grid_indices(settings.resolution, sampled)))
        self.timer.add("lamps", started)
        self.on_the_fly = [lamp for lamp in self.lamps if lamp.mode == "ON_THE_FLY"]
        if self.auto is not None:
            self.auto.distant, self.auto.report["distant_light"] = distant_world(
                self.scene, self.depsgraph(), settings.lmax)

        self.grid_rounds = []  # Auto: each finished grid's resolution and surface-error estimate
        self.allocate()
        self.memory = self.estimate_memory()
        refusal = self.memory.budget_refusal(settings.memory_budget_mb)
        if self.enforce_memory_budget and refusal:
            raise BakeError(refusal)
        if self.checkpoint_folder is not None:
            self._open_checkpoint()
        taken = set(self.resumed)
        self.pending = [batch for batch in self.pending if batch not in taken]
        self.done = len(self.resumed)
        self._phase = "running"
        resumed = f", {len(self.resumed)} resumed from the checkpoint" if self.resumed else ""
        self.report_progress(f"baking {int(np.prod(settings.resolution))} probes in {len(self.todo)} render "
                             f"batch(es){resumed}; {self.memory.describe()}")

    def lay_out(self):
        """The grid of ``settings.resolution`` in the volume object's box, its capture layout and render batches."""
        settings, obj = self.settings, self.volume_object
        self.world_from_grid = volume_transform(obj, settings.resolution)
        linear = self.world_from_grid[:3, :3]
        if not np.all(np.isfinite(self.world_from_grid)) or abs(np.linalg.det(linear)) < 1e-12 * max(
                1e-300, np.max(np.abs(linear))) ** 3:
            raise BakeError(f"volume {obj.name!r} has zero size or scale along an axis")
        self.layout = probe_batch.CaptureLayout(self.capture_path, settings.capture_resolution, settings.lmax)
        self.cell_size = capture.smallest_cell_size(self.world_from_grid)
        self.fd_step = settings.fd_step * self.cell_size
        self.probes_per_render = capture.probes_per_render(
            settings.capture_resolution, settings.probes_per_render, settings.memory_budget_mb)
        self.render_batches = partition.render_batches(settings.resolution, self.probes_per_render)
        index, count = settings.part
        self.todo = partition.part_render_batches(settings.resolution, self.probes_per_render, index, count)

    def allocate(self):
        """Empty per-probe arrays for the grid and no batch done."""
        settings = self.settings
        total = int(np.prod(settings.resolution))
        count = sh.coeff_count(settings.lmax)
        self.coefficients = np.zeros((total, count, 3), dtype=np.float32)
        self.gradients = None if settings.gradient_mode == "NONE" else np.zeros((total, 3, count, 3), dtype=np.float32)
        self.backface_fraction = np.zeros(total, dtype=np.float32)
        self.noise = np.zeros(total, dtype=np.float32)
        self.probe_state = np.zeros(total, dtype=np.uint8)
        self.relocation = np.zeros((total, 3), dtype=np.float32)  # world move to the capture position
        # (on-the-fly lamps, probes, nodes of a probe's block): visibility_grid's block layout
        self.lamp_visibility = np.ones((len(self.on_the_fly), total, int(np.prod(self.stored_refinement))),
                                       dtype=np.float32)
        self.kept = None  # Auto: the volume it keeps, decided after the grid's check probes
        self.invalid_found = 0
        self.relocated = 0
        self.done = 0
        self.pending = list(self.todo)

    def step(self):
        """Bake the next render batch; True once every batch of this bake is done."""
        if self._phase == "stepped":
            return True
        if self._phase != "running":
            raise BakeError("step() needs a started bake that has not finished or been cancelled")
        try:
            if self.pending:
                batch = self.pending[0]
                before = self._counters()
                self._bake_batch(batch)
                if self.checkpoint is not None and not self.grid_rounds:  # it holds the first grid only
                    self._write_checkpoint(batch, before)
                self.pending.pop(0)
                self.done += 1
                self.report_progress(f"rendered batch {self.done}/{len(self.todo)}")
            if self.done == len(self.todo):
                if self.auto is not None and self.refine_grid():  # a finer grid's batches come next
                    return False
                self._phase = "stepped"
        except BaseException:
            self._phase = "failed"
            # A Ctrl-C or SIGTERM can land inside a renderer's own cleanup, or just after its folder was
            # made; removed here, where no second interrupt is pending.
            shutil.rmtree(self._batch_directory, ignore_errors=True)
            raise
        return self._phase == "stepped"

    def finish(self):
        """Assemble the ProbeVolume (dilation for a whole bake, part metadata for a part) and the report."""
        while self._phase == "running":
            self.step()
        if self._phase != "stepped":
            raise BakeError("finish() needs a bake whose batches have all been rendered")
        volume = self.kept if self.kept is not None else self.assemble()
        report = bake_report(self, volume)
        if self.settings.part[1] == 1:  # a part keeps no run-dependent data, so a re-run part writes the same bytes
            volume.metadata["timings"] = report["timings"]
        self._phase = "finished"
        self.fraction = 1.0
        self.report_progress(f"bake finished in {report['timings']['total']:.1f} s")
        return BakeResult(volume, report, self.checkpoint)

    def assemble(self):
        """The ProbeVolume of the batches baked so far (dilated for a whole bake, part metadata for a part)."""
        settings = self.settings
        resolution = tuple(settings.resolution)
        index, count = settings.part
        metadata = {
            "blender_version": bpy.app.version_string,
            "scene": self.scene.name,
            "volume_object": self.volume_object.name,
            "scene_hash": self.scene_hash,
            "capture_path": self.capture_path,
        }
        if count > 1:
            metadata.update(partition.part_metadata(resolution, self.probes_per_render, index, count))
        volume = ProbeVolume(
            resolution, self.world_from_grid, settings.lmax,
            self.coefficients.reshape(resolution + self.coefficients.shape[1:]),
            gradients=None if self.gradients is None else self.gradients.reshape(resolution + self.gradients.shape[1:]),
            backface_fraction=self.backface_fraction.reshape(resolution),
            probe_state=self.probe_state.reshape(resolution),
            relocation=self.relocation.reshape(resolution + (3,)),
            noise=self.noise.reshape(resolution),
            lamps=self.on_the_fly,
            lamp_visibility=visibility_grid.fine_from_blocks(
                self.lamp_visibility.reshape((len(self.on_the_fly),) + resolution + self.lamp_visibility.shape[-1:]),
                self.stored_refinement),
            visibility_refinement=self.stored_refinement,
            settings=settings.to_dict(),
            metadata=metadata,
        )
        if count == 1:
            started = time.perf_counter()
            volume = partition.apply_neighbour_steps(volume)
            self.timer.add("validity", started)
        return volume

    def cancel(self):
        """Abandon the bake. Each step restores the scene before it returns, so nothing is left to undo;
        the checkpoint is kept for a resume. Never raises."""
        if self._phase not in ("finished", "cancelled"):
            self._phase = "cancelled"

    # Helpers used by CaptureRenderer ------------------------------------------------------------

    def warn(self, message):
        if message not in self.warnings:
            self.warnings.append(message)

    def scene_objects(self):
        """Every original object the render sees, instanced collections included (once each)."""
        seen = {}
        for obj in self.view_layer.objects:
            seen[obj.as_pointer()] = obj
        for datablock in self.depsgraph().ids:
            if isinstance(datablock, bpy.types.Object):
                original = datablock.original
                seen.setdefault(original.as_pointer(), original)
        return list(seen.values())

    # Internals (the public ones among them are AutoRounds' helpers too) ----------------------------

    def _settings_from_object(self):
        if self.volume_object is None or not hasattr(self.volume_object, "sh_probes"):
            raise BakeError("no bake settings given and the object has no SH probe settings (register the add-on)")
        return bake_settings_from_object(self.volume_object)

    def depsgraph(self):
        if bpy.context.scene == self.scene and getattr(bpy.context, "view_layer", None) == self.view_layer:
            return bpy.context.evaluated_depsgraph_get()
        depsgraph = self.view_layer.depsgraph
        depsgraph.update()
        return depsgraph

    def _collect_lamps(self):
        notes = []
        lamps = list(blender_lamps.collect_lamps(self.depsgraph(), self.settings.lamp_mode, notes))
        for note in notes:
            self.warn(note)
        if self.settings.emissive_lamps:
            self.emissive_meshes = emissive_meshes.for_grid(self.depsgraph(), self.world_from_grid, self.settings)
        return lamps + [lamp for mesh in self.emissive_meshes for lamp in mesh.lamps]

    def estimate_memory(self):
        settings = self.settings
        world_pixels = _world_map_pixels(compat.rendered_world(self.scene, self.view_layer))
        return memory.estimate_bake_memory(
            memory.resident_mb(), _triangle_count(self.depsgraph()), world_pixels, int(np.prod(settings.resolution)),
            sh.coeff_count(settings.lmax), self.gradients is not None, len(self.lamps), len(self.on_the_fly),
            settings.shadow_rays, self.probes_per_render, self.layout.width * self.layout.height,
            visibility_nodes=int(np.prod(self.stored_refinement)))

    # Checkpoint: every finished render batch's share of the bake's arrays and counters.

    def _open_checkpoint(self):
        manifest = bake_manifest(
            self.scene_hash, self.world_from_grid, self.settings.to_dict(), bpy.app.version_string,
            self.capture_path, self.probes_per_render, len(self.render_batches), self.light_paths,
            [lamp.to_dict() for lamp in self.lamps])
        self.checkpoint = Checkpoint.open(self.checkpoint_folder, manifest, self.resume, self.discard_mismatch)
        if not self.resume:
            return
        for batch in self.todo:
            found = self.checkpoint.read_batch(batch, self._batch_shapes(batch))
            if found is None:
                if self.auto is not None:  # Auto's first batch sets the budget of the later ones: resume a prefix
                    break
                continue
            self._apply_batch(batch, *found)
            self.resumed.append(batch)
        for batch, reason in self.checkpoint.rejected:
            self.warn(f"checkpoint file of render batch {batch} was not used ({reason}); it was rendered again")

    def _counters(self):
        auto = self.auto.progress_counts() if self.auto is not None else None
        return self.invalid_found, self.relocated, self.non_finite_pixels, len(self.warnings), auto

    def _batch_arrays(self, flat):
        arrays = {"coefficients": self.coefficients[flat], "noise": self.noise[flat],
                  "backface_fraction": self.backface_fraction[flat], "probe_state": self.probe_state[flat],
                  "relocation": self.relocation[flat], "lamp_visibility": self.lamp_visibility[:, flat]}
        if self.gradients is not None:
            arrays["gradients"] = self.gradients[flat]
        if self.auto is not None:
            arrays["resolution_error"] = self.auto.resolution_error[flat]
        return arrays

    def _batch_shapes(self, batch):
        arrays = self._batch_arrays(self.render_batches[batch])
        return {name: (value.shape, value.dtype) for name, value in arrays.items()}

    def _write_checkpoint(self, batch, before):
        invalid, relocated, non_finite, warnings, auto = before
        notes = {"invalid_found": self.invalid_found - invalid, "relocated": self.relocated - relocated,
                 "non_finite_pixels": self.non_finite_pixels - non_finite, "warnings": self.warnings[warnings:],
                 "auto": self.auto.progress_state(*auto) if self.auto is not None else None}
        self.checkpoint.write_batch(batch, self._batch_arrays(self.render_batches[batch]), notes)

    def _apply_batch(self, batch, arrays, notes):
        flat = self.render_batches[batch]
        self.coefficients[flat] = arrays["coefficients"]
        self.noise[flat] = arrays["noise"]
        self.backface_fraction[flat] = arrays["backface_fraction"]
        self.probe_state[flat] = arrays["probe_state"]
        self.relocation[flat] = arrays["relocation"]
        self.lamp_visibility[:, flat] = arrays["lamp_visibility"]
        if self.gradients is not None:
            self.gradients[flat] = arrays["gradients"]
        self.invalid_found += int(notes["invalid_found"])
        self.relocated += int(notes["relocated"])
        self.non_finite_pixels += int(notes["non_finite_pixels"])
        for message in notes["warnings"]:
            self.warn(message)
        if self.auto is not None:
            self.auto.resolution_error[flat] = arrays["resolution_error"]
            self.auto.restore_progress_state(notes["auto"])

    def report_progress(self, message):
        if self._phase == "running" or self._phase == "stepped":
            self.fraction = 0.98 * self.done / max(1, len(self.todo))
        if self.progress is not None:
            self.progress(self.fraction, message)

    @contextlib.contextmanager
    def prepared_renderer(self, prefix):
        """A prepared CaptureRenderer for one step's renders; the scene is restored and its images removed
        when the block ends, however it ends."""
        changes = SceneChanges()
        # Named before it exists, so that step() can remove it whenever an interrupt lands.
        directory = self._batch_directory = os.path.join(tempfile.gettempdir(), f"{prefix}{uuid.uuid4().hex}")
        os.mkdir(directory, 0o700)
        started = time.perf_counter()
        try:
            renderer = CaptureRenderer(self, changes, directory)
            renderer.prepare()
            self.timer.add("sync", started)
            yield renderer
        finally:
            for problem in changes.restore():
                self.warn(problem)
            shutil.rmtree(directory, ignore_errors=True)

    def _bake_batch(self, batch_index):
        settings, layout = self.settings, self.layout
        flat = self.render_batches[batch_index]
        positions = capture.grid_positions(self.world_from_grid, capture.grid_indices(settings.resolution, flat))
        seed = capture.render_seed(settings.seed, batch_index)
        if self.auto is not None and self.auto.distant is not None:  # distant light only: nothing to render
            coefficients, gradient = self.auto.distant_light(positions, self.lamps, self.gradients is not None)
            self.coefficients[flat] = coefficients
            if gradient is not None:
                self.gradients[flat] = gradient
            return
        with self.prepared_renderer("sh_probes_bake_") as renderer:
            survey = renderer.survey(positions, seed)
            invalid = validity.invalid_mask(survey.backface_fraction, settings.validity_threshold)
            relocated = np.zeros(len(flat), dtype=bool)
            moves = np.zeros((len(flat), 3))
            if np.any(invalid):
                offsets = validity.relocation_offsets(
                    layout.directions, survey.backfacing >= 0.5, survey.distances, self.cell_size)
                movable = invalid & np.any(offsets != 0.0, axis=1)
                if np.any(movable):
                    moved = positions[movable] + offsets[movable]
                    second = renderer.survey(moved, seed)
                    freed = ~validity.invalid_mask(second.backface_fraction, settings.validity_threshold)
                    relocated[movable] = freed
                    positions[relocated] = moved[freed]
                    moves[relocated] = offsets[relocated]
                    survey = survey.take(relocated, second.subset(freed))
            still_invalid = invalid & ~relocated
            first = renderer.radiance(positions, seed)
            groups = [(np.arange(len(flat)), layout, survey, first)]  # (probe numbers, layout, survey, captures)
            if self.auto is not None:
                groups = self.auto_captures(renderer, flat, positions, seed, survey, first, ~still_invalid)
            if self.auto is not None and len(self.pending) == 1:  # the grid's last batch: the scene is synced
                self.rendered_checks = self.render_checks(renderer)
            shifted = None
            if settings.gradient_mode == "FINITE_DIFFERENCE":
                shifted = [renderer.radiance(positions + sign * self.fd_step * np.eye(3)[axis], seed)[0]
                           for axis in range(3) for sign in (1.0, -1.0)]

        started = time.perf_counter()
        coefficients, noise, gradient = probe_batch.project_captures(
            groups, len(flat), settings.lmax, settings.gradient_mode == "ANALYTIC")
        if settings.gradient_mode == "FINITE_DIFFERENCE":
            gradient = probe_batch.finite_difference_gradients(shifted, layout.basis, self.fd_step)
        started = self.timer.add("projection", started)

        if self.lamps:
            visibility = self.shadowed(self.ray_ids("probes", flat), positions)
            if not self.refined_visibility:  # the probes' own rays are the on-the-fly lamps' visibility grid
                self.lamp_visibility[:, flat, 0] = visibility[self.on_the_fly_rows]
            coefficients, gradient = probe_batch.add_baked_lamps(
                coefficients, gradient, self.lamps, visibility, positions, settings.lmax)
        started = self.timer.add("lamps", started)
        if self.refined_visibility:
            nodes = len(flat) * int(np.prod(self.stored_refinement))
            rays = nodes * blender_lamps.rays_per_point(self.on_the_fly, settings.shadow_rays)
            if rays >= NODE_RAYS_WORTH_A_LINE:
                self.report_progress(f"batch {self.done + 1}/{len(self.todo)}: casting {rays:,} shadow rays at "
                                     f"{nodes:,} visibility nodes")
            self.lamp_visibility[:, flat] = self.node_visibility(flat, self.stored_refinement)
            started = self.timer.add("visibility", started)

        coefficients, gradient = probe_batch.apply_window(coefficients, gradient, settings)
        self.coefficients[flat] = coefficients
        if gradient is not None:
            self.gradients[flat] = gradient
        self.noise[flat] = noise
        self.backface_fraction[flat] = survey.backface_fraction
        self.probe_state[flat] = validity.probe_states(~still_invalid, relocated)
        self.relocation[flat] = moves
        self.invalid_found += int(np.count_nonzero(invalid))
        self.relocated += int(np.count_nonzero(relocated))
        self.timer.add("projection", started)


def bake_volume(scene, volume_object, settings=None, progress=None, capture_path=None, **options):
    """Run a whole bake: start, step until done, finish. ``options`` are Bake's checkpoint and memory
    keywords. Raises only BakeError (BakeCancelled for Ctrl-C); the scene is restored in every case."""
    bake = Bake(scene, volume_object, settings, progress, capture_path, **options)
    try:
        bake.start()
        while not bake.step():
            pass
        return bake.finish()
    except BakeError:
        bake.cancel()
        raise
    except KeyboardInterrupt:
        bake.cancel()
        raise BakeCancelled("bake cancelled; the scene is restored") from None
    except SHProbesError as error:
        bake.cancel()
        raise BakeError(str(error)) from error
    except Exception as error:
        bake.cancel()
        raise BakeError(f"bake failed: {type(error).__name__}: {error}") from error


def volume_transform(volume_object, resolution):
    """world_from_grid (4, 4) float64 of ``volume_object``'s grid of ``resolution`` probes."""
    return np.asarray(volume_object.matrix_world, dtype=np.float64) @ local_from_grid(
        resolution, volume_object.empty_display_size)


def _triangle_count(depsgraph):
    """Triangles Cycles will hold: those of every evaluated mesh, each mesh once (instances share it)."""
    meshes = {}
    for obj in depsgraph.objects:
        if obj.type == 'MESH' and obj.data is not None:
            meshes[obj.data.as_pointer()] = len(obj.data.loops) - 2 * len(obj.data.polygons)
    return sum(meshes.values())


# Snapshot entries that are the user's view of the file, not what a render sees: selection, active and
# viewport-hidden objects, user counts, the 3D cursor, tool settings and the add-on's own bake state.
_VIEW_STATE = {"view_layers": ("active_object", "selected", "hidden"),
               "scene": ("cursor", "tool_settings", "sh_probes")}


def scene_content_hash(scene, depsgraph):
    """Digest of what a bake of ``scene`` renders, for matching a checkpoint whether or not the file was
    saved since: ``scene_state.snapshot`` (every render, Cycles, object, light, world, material and
    node value) without the view state, plus every evaluated mesh's vertices and faces."""
    content = snapshot(scene)
    content.pop("data")
    for layer in content["view_layers"].values():
        for key in _VIEW_STATE["view_layers"]:
            layer.pop(key)
    for key in _VIEW_STATE["scene"]:
        content["scene"].pop(key, None)
    digest = hashlib.sha256(json.dumps(content, sort_keys=True, default=str).encode("utf-8"))
    meshes = sorted(((obj.name, obj.data) for obj in depsgraph.objects if obj.type == 'MESH' and obj.data is not None),
                    key=lambda item: item[0])
    for name, mesh in meshes:
        vertices = np.empty(3 * len(mesh.vertices), dtype=np.float32)
        mesh.vertices.foreach_get("co", vertices)
        corners = np.empty(len(mesh.loops), dtype=np.int32)
        mesh.loops.foreach_get("vertex_index", corners)
        sizes = np.empty(len(mesh.polygons), dtype=np.int32)
        mesh.polygons.foreach_get("loop_total", sizes)
        digest.update(name.encode("utf-8") + b"\0" + vertices.tobytes() + corners.tobytes() + sizes.tobytes())
    return "content:" + digest.hexdigest()


def _world_map_pixels(world):
    """Pixels of the importance map Cycles builds for the rendered ``world`` (``memory.world_map_pixels``);
    a world varies when anything but its Background node feeds its output."""
    if world is None or world.node_tree is None or not hasattr(world, "cycles"):
        return 0
    varies = any(link.to_node.type != 'OUTPUT_WORLD' for link in world.node_tree.links)
    return memory.world_map_pixels(world.cycles.sampling_method, world.cycles.sample_map_resolution, varies)


def _plain(value):
    return value if isinstance(value, (bool, int, float, str)) else str(value)
