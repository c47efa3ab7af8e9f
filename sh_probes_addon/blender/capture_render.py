"""The capture's renders: Cycles film and render settings, the geometry ('survey') and radiance
passes, and ``CaptureRenderer``, which renders one bake step's captures.

Every scene change goes through a ``scene_state.SceneChanges`` that the caller restores. The
radiance pass renders with the light paths that ``capture.radiance_light_paths`` derives from the
scene's (one bounce fewer: a probe holds what a diffuse surface at its position receives); the
geometry pass renders the survey material and world with no bounces. ``CaptureRenderer.render`` is the
one place a bake renders: tests wrap it to count renders and inject faults. docs/capture.md describes the passes.
"""

import contextlib
import os
import time

import bpy
import numpy as np

from .. import capture, quality
from ..errors import BakeError
from . import osl_camera
from .capture_io import CAPTURE_LAYER_NAME_BYTES, render_capture, use_exr_output
from .compat import node_tree, rendered_node_tree, rendered_world, world_slot

__all__ = ["CENTRED_SAMPLES", "CaptureRenderer", "LIGHT_PATH_SETTINGS", "SAMPLING_PATTERN", "SCRAMBLING_DISTANCE",
           "render_view_layer", "use_capture_film", "use_capture_samples"]

# Scene Cycles settings the capture honours and the report lists.
LIGHT_PATH_SETTINGS = (
    "max_bounces", "diffuse_bounces", "glossy_bounces", "transmission_bounces", "volume_bounces",
    "transparent_max_bounces", "sample_clamp_direct", "sample_clamp_indirect", "caustics_reflective",
    "caustics_refractive", "blur_glossy", "light_sampling_threshold", "use_light_tree", "use_fast_gi",
    "ao_bounces_render",
)
# What the geometry pass overrides: no bounces (the survey material is pure emission) and no clamps.
_SURVEY_LIGHT_PATHS = {"max_bounces": 0, "sample_clamp_direct": 0.0, "sample_clamp_indirect": 0.0}

# Cycles puts every pixel's first sample at its centre, whatever the seed; the capture renders from the
# second on, whose sub-pixel positions are uniform. Kept, the centre weighs 1/N in an N-sample capture
# (docs/capture.md, "Sub-pixel positions"; benchmarks/capture_subpixel.py).
CENTRED_SAMPLES = 1

# Cycles' blue-noise pattern (AUTOMATIC) keeps the longest sequence its session has rendered, so a render
# depends on the ones before it and a resumed bake would not repeat an uninterrupted one; Tabulated
# Sobol does not (docs/capture.md, "Sampling pattern"; benchmarks/capture_subpixel.py --compare pattern).
SAMPLING_PATTERN = 'TABULATED_SOBOL'
# A scrambling distance under 1 shares sample positions between pixels, the two copies' included: the
# two-copy noise estimate then reads low (0 at distance 0) while the bake's noise grows (docs/capture.md).
SCRAMBLING_DISTANCE = 1.0

# The radiance capture's render settings: exact pixel values of the bake's own samples.
_CYCLES_CAPTURE = {
    "use_denoising": False,
    "use_adaptive_sampling": False,
    "use_animated_seed": False,
    "auto_scrambling_distance": False,  # SCRAMBLING_DISTANCE holds
    "pixel_filter_type": 'BOX',
    "filter_width": 1.0,  # one-pixel box: samples stay inside their pixel, tiles never bleed
    "time_limit": 0.0,
    "use_sample_subset": False,  # use_capture_samples turns it on from CENTRED_SAMPLES, with the count
    "film_exposure": 1.0,
    "use_layer_samples": 'IGNORE',
    "use_camera_cull": False,
    "use_distance_cull": False,
    "film_transparent_glass": False,
}
_RENDER_CAPTURE = {
    "resolution_percentage": 100,
    "pixel_aspect_x": 1.0,
    "pixel_aspect_y": 1.0,
    "use_border": False,
    "film_transparent": False,
    "use_persistent_data": True,  # the geometry, radiance and shifted renders of a step share one sync
    "use_compositing": False,
    "use_sequencer": False,
    "use_motion_blur": False,
    "use_multiview": False,
    "use_stamp": False,
    "use_freestyle": False,  # its strokes would be drawn over the capture (the bpy wheel crashes in them)
    "dither_intensity": 0.0,
    "use_file_extension": True,
    "use_overwrite": True,
    "use_placeholder": False,
}


class CaptureRenderer:
    """The renders of one step of ``bake`` (a ``bake.Bake``, whose counters and timer it updates). Every
    scene change goes through ``changes`` (restored by the caller); images go to ``directory``."""

    def __init__(self, bake, changes, directory):
        self.bake = bake
        self.scene = bake.scene
        self.view_layer = bake.view_layer
        self.settings = bake.settings
        self.layout = bake.layout
        self.changes = changes
        self.directory = directory
        self._compiled = (None, None)
        self._renders = 0
        self.light_paths, self.emission_only = bake.capture_light_paths

    # Settings ------------------------------------------------------------------------------------

    def prepare(self):
        """Settings shared by every render of the step, and the datablocks the capture needs."""
        scene, changes = self.scene, self.changes
        user_camera = scene.camera
        use_capture_film(changes, scene, self.view_layer)
        if len(self.view_layer.name.encode("utf-8")) > CAPTURE_LAYER_NAME_BYTES:
            changes.set(self.view_layer, "name", "sh_probes capture")  # 4.5 cuts longer EXR channel names
        if scene.cycles.dicing_camera is None and user_camera is not None:
            changes.set(scene.cycles, "dicing_camera", user_camera)  # adaptive subdivision as the user renders

        camera_data = changes.adopt("cameras", bpy.data.cameras.new("sh_probes capture"))
        self.camera = changes.adopt("objects", bpy.data.objects.new("sh_probes capture", camera_data))
        if self.bake.capture_path == 'TILED':
            self.camera.rotation_euler = (0.0, 0.0, 0.0)
        else:
            osl_camera.configure_panorama(camera_data)
            self.camera.rotation_euler = osl_camera.PANORAMA_ROTATION
        changes.set(scene, "camera", self.camera)
        if self.emission_only:  # what the surface sees emitted: Emission + Environment (docs/capture.md)
            changes.set(self.view_layer, "use_pass_emit", True)
            changes.set(self.view_layer, "use_pass_environment", True)
        self._hide_lamps_and_mirror_diffuse()
        self._radiance_world = self._world_as_diffuse_rays_see_it()
        # A world volume would fog the geometry pass's rays: then it runs under a plain world, at the
        # cost of synchronising the scene's world again at every radiance pass after it.
        self._survey_world = self._make_survey_world() if _has_volume(self._world()) else None
        self._survey_material = self._make_survey_material()

    def _hide_lamps_and_mirror_diffuse(self):
        """Lamps are added analytically, so camera rays must not see them, and their light reaches one
        bounce fewer (``capture.lamp_capture_bounces``); every other object and the world is seen by
        probe rays exactly as a diffuse bounce sees it (so hidden-from-camera light cards count and
        camera-only backdrops do not), and holdout / shadow-catcher / indirect-only flags, which only
        make sense for a final image, are off."""
        changes = self.changes
        for obj in self.bake.scene_objects():
            try:
                if obj.type == 'LIGHT':
                    changes.set(obj, "visible_camera", False)
                    self._lamp_bounces(obj.data)
                else:
                    changes.set(obj, "visible_camera", obj.visible_diffuse)
                    changes.set(obj, "is_holdout", False)
                    changes.set(obj, "is_shadow_catcher", False)
            except (AttributeError, TypeError, RuntimeError):
                self.bake.warn(f"object {obj.name!r} is not editable (linked?): its visibility was left as is")
        world = self.scene.world
        if world is not None:
            changes.set(world.cycles_visibility, "camera", world.cycles_visibility.diffuse)

        def visit(layer_collection):
            changes.set(layer_collection, "holdout", False)
            changes.set(layer_collection, "indirect_only", False)
            for child in layer_collection.children:
                visit(child)

        visit(self.view_layer.layer_collection)

    def _lamp_bounces(self, light):
        bounces = capture.lamp_capture_bounces(self.changes.original(light.cycles, "max_bounces"))
        if bounces is None:
            self.changes.set(light, "energy", 0.0)
        else:
            self.changes.set(light.cycles, "max_bounces", bounces)

    def _world(self):
        return rendered_world(self.scene, self.view_layer)

    def _world_as_diffuse_rays_see_it(self):
        """A probe's rays are camera rays that stand for a surface's diffuse rays, so a world whose nodes read
        Light Path's Is Camera Ray (a backdrop for the camera, other light for the scene) renders, in the
        capture, from a copy that reads 0 there (node groups are left as they are). Returns (owner,
        attribute, copy), the copy set in ``compat.world_slot``, or None when the world reads no such output."""
        world = self._world()
        tree = rendered_node_tree(world) if world is not None else None
        if not any(node.type == 'LIGHT_PATH' and node.outputs["Is Camera Ray"].is_linked
                   for node in (tree.nodes if tree is not None else ())):
            return None
        copy = self.changes.adopt("worlds", world.copy())
        nodes, links = copy.node_tree.nodes, copy.node_tree.links
        zero = nodes.new("ShaderNodeValue")
        zero.outputs[0].default_value = 0.0
        for node in list(nodes):
            if node.type == 'LIGHT_PATH':
                for link in list(node.outputs["Is Camera Ray"].links):
                    links.new(zero.outputs[0], link.to_socket)  # replaces the link into that input
        owner, attribute = world_slot(self.scene, self.view_layer)
        self.changes.set(owner, attribute, copy)
        return owner, attribute, copy

    def _make_survey_world(self):
        world = self.changes.adopt("worlds", bpy.data.worlds.new("sh_probes survey"))
        node_tree(world)
        world.cycles.sampling_method = 'NONE'
        return world

    def _make_survey_material(self):
        """Emission of (ray length, back-facing, 1) on every surface: the geometry pass's encoding."""
        material = self.changes.adopt("materials", bpy.data.materials.new("sh_probes survey"))
        node_tree(material)
        nodes, links = material.node_tree.nodes, material.node_tree.links
        nodes.clear()
        output = nodes.new("ShaderNodeOutputMaterial")
        emission = nodes.new("ShaderNodeEmission")
        light_path = nodes.new("ShaderNodeLightPath")
        geometry = nodes.new("ShaderNodeNewGeometry")
        combine = nodes.new("ShaderNodeCombineXYZ")
        links.new(light_path.outputs["Ray Length"], combine.inputs["X"])
        links.new(geometry.outputs["Backfacing"], combine.inputs["Y"])
        combine.inputs["Z"].default_value = 1.0
        links.new(combine.outputs["Vector"], emission.inputs["Color"])
        emission.inputs["Strength"].default_value = 1.0
        links.new(emission.outputs["Emission"], output.inputs["Surface"])
        return material

    def _use_pass(self, kind):
        """Switch between the geometry pass ('survey') and the radiance pass's light paths ('radiance')."""
        scene, layer, changes = self.scene, self.view_layer, self.changes
        survey = kind == 'survey'

        def use(owner, name, value):
            changes.set(owner, name, value if survey else radiance(owner, name))

        def radiance(owner, name):  # the radiance pass's value: the user's, or the world copy in its slot
            if self._radiance_world is not None and self._radiance_world[:2] == (owner, name):
                return self._radiance_world[2]
            return changes.original(owner, name)

        if self._survey_world is not None:
            use(scene, "world", self._survey_world)
            if hasattr(layer, "world_override"):
                use(layer, "world_override", None)
        changes.set(scene.render, "film_transparent", survey)  # the survey's misses read 0 (capture.survey_traced)
        use(layer, "material_override", self._survey_material)
        use(layer, "use_pass_normal", True)
        use(layer, "use_pass_mist", True)
        for mesh in self.bake.emissive_meshes:  # its direct light is an area lamp's; black, so nothing behind shows
            changes.set(mesh.object, "is_holdout", not survey)
        paths = _SURVEY_LIGHT_PATHS if survey else self.light_paths
        for name in _SURVEY_LIGHT_PATHS.keys() | self.light_paths.keys():
            changes.set(scene.cycles, name, paths.get(name, changes.original(scene.cycles, name)))

    # Rendering -----------------------------------------------------------------------------------

    def render(self, width, height, seed, samples):
        """One Cycles render of ``width`` x ``height`` pixels at ``samples`` with ``seed``: its passes
        {'combined': (H, W, 4), 'normal': (H, W, 3)?} float32. Every capture render goes through here."""
        scene, changes = self.scene, self.changes
        changes.set(scene.render, "resolution_x", int(width))
        changes.set(scene.render, "resolution_y", int(height))
        changes.set(scene.cycles, "seed", int(seed))
        use_capture_samples(changes, scene.cycles, samples)
        self._renders += 1
        stem = os.path.join(self.directory, f"capture_{self._renders:05d}")
        changes.set(scene.render, "filepath", stem)
        started = time.perf_counter()
        passes, cycles_sync = render_capture(scene, self.view_layer, stem, "capture image")
        self.bake.timer.add("render", started)
        # Cycles' own scene synchronisation counts as sync, not render.
        self.bake.timer.seconds["render"] -= cycles_sync
        self.bake.timer.seconds["sync"] += cycles_sync
        self.bake.render_count += 1
        self.bake.rendered_rays += int(width) * int(height) * int(samples)
        return passes

    def _tiles(self, positions, seed, samples):
        """Tiled capture of ``positions`` (n, 3): passes cut into (COPIES, n, P, C)."""
        n, resolution = len(positions), self.layout.resolution
        key = (positions.tobytes(), resolution)
        if self._compiled[0] != key:
            started = time.perf_counter()
            source = osl_camera.capture_source(positions, resolution)
            self._compiled = (key, osl_camera.compile_source(source, self.directory))
            self.bake.timer.add("sync", started)
        osl_camera.configure_custom(self.camera.data, self._compiled[1])
        tile_count = capture.COPIES * n
        width, height = capture.image_size(tile_count, resolution)
        passes = self.render(width, height, seed, samples)
        return {
            name: capture.split_tiles(image, resolution, tile_count).reshape(capture.COPIES, n, -1, image.shape[2])
            for name, image in passes.items()
        }

    def _panoramas(self, positions, seed, samples):
        """One equirect render per probe and copy (the fallback path): passes as (COPIES, n, P, C)."""
        out = {}
        for copy in range(capture.COPIES):
            for probe, position in enumerate(positions):
                self.camera.location = tuple(position)
                passes = self.render(self.layout.width, self.layout.height,
                                      capture.render_seed(seed, 1 + capture.COPIES * probe + copy), samples)
                for name, image in passes.items():
                    if name not in out:
                        out[name] = np.empty((capture.COPIES, len(positions), image.shape[0] * image.shape[1],
                                              image.shape[2]), dtype=np.float32)
                    out[name][copy, probe] = image.reshape(-1, image.shape[2])
        return out

    def _capture(self, positions, seed, samples):
        if self.bake.capture_path == 'TILED':
            return self._tiles(positions, seed, samples)
        return self._panoramas(positions, seed, samples)

    @contextlib.contextmanager
    def using_layout(self, layout):
        """Capture with ``layout`` (a probe_batch.CaptureLayout) inside the block; the layout before it after."""
        before, self.layout = self.layout, layout
        try:
            yield layout
        finally:
            self.layout = before

    def survey(self, positions, seed):
        """Geometry pass at ``positions`` (n, 3): a capture.Survey. Raises BakeError when the camera
        traced nothing (an OSL camera Cycles could not run renders black)."""
        self._use_pass('survey')
        passes = self._capture(positions, seed, capture.GEOMETRY_SAMPLES)
        color = passes["combined"][..., :3]
        if "mist" not in passes:
            raise BakeError("Cycles wrote no Mist pass for the geometry pass")
        if not capture.survey_traced(color, passes["mist"][..., 0]):
            raise BakeError(
                "the capture camera rendered nothing: this Cycles could not run the OSL camera "
                f"(device {osl_camera.device_backend(self.scene)}); bake on the CPU or use the panorama capture path"
            )
        if "normal" not in passes:
            raise BakeError("Cycles wrote no Normal pass for the geometry pass")
        return capture.decode_survey(color.mean(axis=0), passes["normal"].mean(axis=0), self.layout.directions)

    def radiance(self, positions, seed, samples=None):
        """Radiance capture at ``positions`` (n, 3), ``samples`` per copy (the bake's by default):
        (mean, copy_a, copy_b), each (n, P, 3) float64, NaN / Inf repaired (``quality.repair_non_finite``)."""
        self._use_pass('radiance')
        passes = self._capture(positions, seed, samples or self.bake.samples_per_copy)
        if self.emission_only:
            if "emission" not in passes or "environment" not in passes:
                raise BakeError("Cycles wrote no Emission or Environment pass for the zero-bounce capture")
            copies = passes["emission"] + passes["environment"]
        else:
            copies = passes["combined"][..., :3]
        copies, non_finite, rejected = quality.repair_non_finite(copies)
        if rejected:
            raise BakeError(f"probes at {positions[rejected].round(4).tolist()} rendered NaN or Inf in over "
                            f"{quality.REJECT_NON_FINITE_FRACTION:.0%} of their directions in every copy (a broken "
                            "shader or an emitter of infinite strength?); fix the scene or move the volume")
        if non_finite:
            self.bake.non_finite_pixels += non_finite
            self.bake.warn("NaN or Inf capture pixels (fireflies) were repaired from the other copy or the probe's "
                           "mean; the report's non_finite_pixels counts them")
        return copies.mean(axis=0), copies[0], copies[1]


def _has_volume(world):
    """Whether ``world``'s active output has a Volume shader linked."""
    tree = rendered_node_tree(world) if world is not None else None
    if tree is None:
        return False
    output = next((node for node in tree.nodes if node.type == 'OUTPUT_WORLD' and node.is_active_output), None)
    return output is not None and output.inputs["Volume"].is_linked


def render_view_layer(scene):
    """The view layer a render of ``scene`` uses: the context's when it is this scene's, else the first."""
    context_layer = getattr(bpy.context, "view_layer", None)
    if bpy.context.scene == scene and context_layer is not None:
        return context_layer
    return scene.view_layers[0]


def use_capture_samples(changes, cycles, samples):
    """``samples`` per pixel after the centred ones (``CENTRED_SAMPLES``), through ``changes``: Cycles'
    sample subset from there on, set together with the count, so the two never disagree."""
    changes.set(cycles, "use_sample_subset", True)
    changes.set(cycles, "sample_offset", CENTRED_SAMPLES)
    changes.set(cycles, "samples", CENTRED_SAMPLES + int(samples))
    changes.set(cycles, "sample_subset_length", int(samples))


def use_capture_film(changes, scene, view_layer=None):
    """Cycles with the capture's film and render settings and EXR output, through ``changes``, rendering
    ``view_layer`` (``render_view_layer``'s by default) alone: another layer in the render result made
    Blender's multilayer EXR writer fail, and a layer the user does not render wrote no passes."""
    view_layer = render_view_layer(scene) if view_layer is None else view_layer
    for layer in scene.view_layers:
        changes.set(layer, "use", layer == view_layer)
    changes.set(scene.render, "engine", 'CYCLES')
    for name, value in _RENDER_CAPTURE.items():
        changes.set(scene.render, name, value)
    for name, value in _CYCLES_CAPTURE.items():
        changes.set(scene.cycles, name, value)
    changes.set(scene.cycles, "sampling_pattern", SAMPLING_PATTERN)
    changes.set(scene.cycles, "scrambling_distance", SCRAMBLING_DISTANCE)
    use_exr_output(changes, scene.render.image_settings)
