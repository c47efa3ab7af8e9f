"""Project the world's environment straight into SH, without rendering: the ``sh_probes.project_world``
operator and the bpy code that reads a world node tree and images.

What a world may contain (anything else raises SHProbesError naming the node; docs/quality.md):
- no node tree (``use_nodes`` off): the world colour;
- World Output <- Background, whose Color is a constant, an RGB node, an Environment Texture
  (equirectangular), or a Mix node (Color, Multiply, unclamped, constant factor) of one of those with a
  constant or RGB colour; Strength is a constant;
- in front of the Environment Texture's Vector: nothing, a Texture Coordinate's Generated output
  (the view direction), or a chain of Mapping nodes with constant inputs over it.
The maths is in the bpy-free ``environment`` module.
"""

import os
from dataclasses import dataclass, field

import bpy
import numpy as np
from bpy.props import EnumProperty, FloatVectorProperty, IntProperty, StringProperty
from mathutils import Matrix

from .. import environment
from ..errors import SHProbesError
from ..settings import BakeSettings
from ..sh import CUBEMAP_FACES
from . import compat, operators, props
from . import lamps as blender_lamps

WORLD_PROBE_NAME = "World Probe"

# File stems of the six faces in a cube-map folder, in CUBEMAP_FACES order (px or posx, ...).
CUBEMAP_FILE_STEMS = (("px", "posx"), ("nx", "negx"), ("py", "posy"), ("ny", "negy"), ("pz", "posz"), ("nz", "negz"))

# Byte images hold encoded values; these colour spaces decode without a colour-management round trip.
_RAW_BYTE_COLORSPACES = ("Non-Color", "Linear Rec.709")


@dataclass
class WorldLight:
    """A world reduced to what ``environment.project_environment`` needs.

    kind: 'CONSTANT' (``color`` is the radiance) or 'ENVIRONMENT' (``image`` looked up through
    ``lookup_from_world`` and scaled by ``color``, which holds the strength and any colour multiplier).
    """

    kind: str
    color: tuple
    image: object = None
    lookup_from_world: np.ndarray = field(default_factory=lambda: np.eye(3))
    summary: str = ""

    def coefficients(self, lmax):
        """SH (K, 3) of the world's radiance."""
        if self.kind == "CONSTANT":
            return environment.constant_environment(self.color, lmax)
        return environment.project_environment(
            lmax, image=image_pixels(self.image), lookup_from_world=self.lookup_from_world, multiplier=self.color
        )


def _refuse(world, message):
    raise SHProbesError(f"world '{world.name}': {message}; see docs/quality.md for the node setups sh_probes projects")


def _constant_input(world, socket, what):
    """The default value of an unlinked socket, as floats; a linked one is refused."""
    if socket.is_linked:
        _refuse(world, f"{what} is driven by node '{socket.links[0].from_node.name}', "
                       "which cannot be evaluated analytically")
    value = socket.default_value
    return tuple(float(v) for v in value) if hasattr(value, "__len__") else float(value)


def _socket(node, identifier):
    """An input socket by identifier, disabled ones included (lookup by name skips those, and a Mix node's
    inputs share their names across data types)."""
    return next(socket for socket in node.inputs if socket.identifier == identifier)


def _source(socket):
    """The node and output socket feeding an input socket (through reroutes), or (None, None)."""
    while socket.is_linked:
        link = socket.links[0]
        if not link.is_valid or link.is_muted:
            return None, None
        node = link.from_node
        if node.bl_idname != "NodeReroute":
            return node, link.from_socket
        socket = node.inputs[0]
    return None, None


def read_world(world):
    """The world as a WorldLight; setups that cannot be evaluated analytically raise SHProbesError."""
    if world is None:
        raise SHProbesError("the scene has no world: there is no environment to project")
    if compat.rendered_node_tree(world) is None:
        return WorldLight("CONSTANT", tuple(float(c) for c in world.color), summary="world colour (no nodes)")
    tree = world.node_tree
    output = tree.get_output_node("CYCLES")
    if output is None:
        _refuse(world, "its node tree has no active World Output node")
    if output.inputs["Volume"].is_linked:
        _refuse(world, "it has a world volume (fog), which is not distant light")
    background, _ = _source(output.inputs["Surface"])
    if background is None:
        return WorldLight("CONSTANT", (0.0, 0.0, 0.0), summary="black (World Output Surface not connected)")
    if background.bl_idname != "ShaderNodeBackground":
        _refuse(world, f"World Output's Surface comes from '{background.name}' ({background.bl_label}); "
                       "only a single Background shader is supported")
    strength = _constant_input(world, background.inputs["Strength"], "Background Strength")
    light = _read_color(world, background.inputs["Color"])
    light.color = tuple(c * strength for c in light.color)
    light.summary += f", strength {strength:g}"
    return light


def _read_color(world, socket):
    node, output = _source(socket)
    if node is None:
        color = _constant_input(world, socket, "the colour")[:3]
        return WorldLight("CONSTANT", color, summary=f"constant colour {tuple(round(c, 4) for c in color)}")
    if node.bl_idname == "ShaderNodeRGB":
        color = tuple(float(c) for c in node.outputs["Color"].default_value[:3])
        return WorldLight("CONSTANT", color, summary=f"RGB node colour {tuple(round(c, 4) for c in color)}")
    if node.bl_idname == "ShaderNodeTexEnvironment":
        return _read_environment(world, node)
    if node.bl_idname == "ShaderNodeMix" and node.data_type == "RGBA" and output.identifier == "Result_Color":
        return _read_multiply(world, node)
    _refuse(world, f"the Background colour comes from '{node.name}' ({node.bl_label}), which cannot be evaluated "
                   "analytically")


def _read_multiply(world, node):
    """A Mix node multiplying one colour source by a constant colour: A (1 - f + f B)."""
    if node.blend_type != "MULTIPLY" or node.clamp_result:
        _refuse(world, f"Mix node '{node.name}' must be an unclamped Multiply to scale the environment's colour")
    factor = _constant_input(world, _socket(node, "Factor_Float"), f"the Factor of '{node.name}'")
    a, b = _socket(node, "A_Color"), _socket(node, "B_Color")
    textures = [socket for socket in (a, b)
                if getattr(_source(socket)[0], "bl_idname", "ShaderNodeRGB") != "ShaderNodeRGB"]
    if len(textures) > 1:
        _refuse(world, f"Mix node '{node.name}' multiplies two textures; only texture times colour is supported")
    texture_socket = textures[0] if textures else a
    other = b if texture_socket is a else a
    light = _read_color(world, texture_socket)
    multiplier = _read_color(world, other)
    factor = min(max(factor, 0.0), 1.0)
    light.color = tuple(c * (1.0 - factor + factor * m) for c, m in zip(light.color, multiplier.color))
    light.summary += f" times {tuple(round(m, 4) for m in multiplier.color)} (factor {factor:g})"
    return light


def _read_environment(world, node):
    if node.projection != "EQUIRECTANGULAR":
        _refuse(world, f"Environment Texture '{node.name}' uses {node.projection} projection; only equirectangular "
                       "is supported")
    if node.image is None:
        _refuse(world, f"Environment Texture '{node.name}' has no image")
    lookup = np.eye(3)
    vector_node, vector_output = _source(node.inputs["Vector"])
    while vector_node is not None and vector_node.bl_idname == "ShaderNodeMapping":
        if not vector_node.mute:  # a muted Mapping passes its Vector through
            values = {name.lower(): _constant_input(world, _socket(vector_node, name),
                                                    f"the {name} of Mapping '{vector_node.name}'")
                      for name in ("Location", "Rotation", "Scale")}
            lookup = lookup @ environment.mapping_matrix(vector_node.vector_type, **values)  # walking upstream
        vector_node, vector_output = _source(vector_node.inputs["Vector"])
    if vector_node is not None and not (
        vector_node.bl_idname == "ShaderNodeTexCoord" and vector_output.identifier == "Generated"
    ):
        _refuse(world, f"the Environment Texture's Vector comes from '{vector_node.name}' "
                       f"({vector_node.bl_label}{'.' + vector_output.name if vector_output else ''}); only Texture "
                       "Coordinate Generated, optionally through Mapping nodes, is a direction lookup")
    rotated = "" if np.allclose(lookup, np.eye(3)) else ", through a Mapping"
    return WorldLight("ENVIRONMENT", (1.0, 1.0, 1.0), node.image, lookup,
                      summary=f"Environment Texture '{node.image.name}'{rotated}")


def image_pixels(image):
    """Linear RGB (H, W, 3) float64 of a Blender image, rows top to bottom (OpenEXR's order).

    Float images come in scene-linear already; byte images are decoded from sRGB, or taken as they
    are for Non-Color and Linear Rec.709. Other byte colour spaces raise SHProbesError.
    """
    width, height = image.size
    if width == 0 or height == 0:
        raise SHProbesError(f"image '{image.name}' could not be loaded ({image.filepath or 'no file'})")
    channels = image.channels
    flat = np.empty(width * height * channels, dtype=np.float32)
    image.pixels.foreach_get(flat)
    pixels = flat.reshape(height, width, channels)[::-1].astype(np.float64)
    rgb = pixels[..., :3] if channels >= 3 else np.repeat(pixels[..., :1], 3, axis=-1)
    if not image.is_float:
        colorspace = image.colorspace_settings.name
        if colorspace == "sRGB":
            rgb = np.where(rgb <= 0.04045, rgb / 12.92, ((rgb + 0.055) / 1.055) ** 2.4)
        elif colorspace not in _RAW_BYTE_COLORSPACES:
            raise SHProbesError(f"image '{image.name}' is an 8-bit image in colour space {colorspace}; use a float "
                                "image (EXR, HDR) or an sRGB, Non-Color or Linear Rec.709 one")
    if not np.all(np.isfinite(rgb)):
        raise SHProbesError(f"image '{image.name}' contains NaN or Inf pixels")
    return rgb


def load_image(path):
    """Pixels (H, W, 3) of an image file (any format Blender reads), loaded and removed again."""
    try:
        image = bpy.data.images.load(os.path.abspath(path), check_existing=False)
    except RuntimeError as error:
        raise SHProbesError(f"{path}: cannot read the image ({error})") from None
    try:
        return image_pixels(image)
    finally:
        bpy.data.images.remove(image)


def cubemap_files(directory):
    """The six face files of a cube-map folder in CUBEMAP_FACES order: px, nx, py, ny, pz, nz (or posx, negx,
    ...) with any image extension, one file per face."""
    if not os.path.isdir(directory):
        raise SHProbesError(f"{directory}: not a folder of cube-map faces")
    by_stem = {}
    for name in sorted(os.listdir(directory)):
        by_stem.setdefault(os.path.splitext(name)[0].lower(), []).append(name)
    files = []
    for (face, *_), stems in zip(CUBEMAP_FACES, CUBEMAP_FILE_STEMS):
        found = [name for stem in stems for name in by_stem.get(stem, [])]
        if len(found) != 1:
            state = "missing" if not found else f"given {len(found)} times ({', '.join(found)})"
            raise SHProbesError(f"{directory}: face {face} ({' or '.join(stems)}.<ext>) is {state}")
        files.append(os.path.join(directory, found[0]))
    return files


def load_cubemap(directory):
    """The faces (6, n, n, 3) of a cube-map folder (see cubemap_files); all faces square and the same size."""
    faces = [load_image(path) for path in cubemap_files(directory)]
    shapes = {face.shape for face in faces}
    n = faces[0].shape[0]
    if shapes != {(n, n, 3)}:
        raise SHProbesError(f"{directory}: cube-map faces must be square and equal in size, got "
                            f"{sorted({face.shape[:2] for face in faces})}")
    return np.stack(faces)


def world_volume(source, lmax, world=None, path="", location=(0.0, 0.0, 0.0), size=1.0):
    """A one-probe ProbeVolume of distant light.

    source 'WORLD' reads ``world`` (bpy.types.World); 'IMAGE' an equirect image file at ``path``;
    'CUBEMAP' a folder of six faces at ``path``.
    """
    if source == "WORLD":
        light = read_world(world)
        coefficients = light.coefficients(lmax)
        described = {"world": world.name, "light": light.summary}
    elif source == "IMAGE":
        coefficients = environment.project_environment(lmax, image=load_image(path))
        described = {"image": os.path.abspath(path)}
    elif source == "CUBEMAP":
        coefficients = environment.project_environment(lmax, faces=load_cubemap(path))
        described = {"cubemap": os.path.abspath(path)}
    else:
        raise ValueError(f"source must be WORLD, IMAGE or CUBEMAP, got {source!r}")
    metadata = {
        "blender_version": bpy.app.version_string,
        "model": "distant environment projected analytically (no render)",
        **described,
    }
    return environment.one_probe_volume(coefficients, location, size, metadata)


# Object types that can occlude, reflect or scatter light: any of them in the render means a probe's
# light is not distant only. Lamps' own geometry types plus hair curves, point clouds and volumes.
_SCENE_GEOMETRY_TYPES = frozenset(blender_lamps.GEOMETRY_TYPES) | {"CURVES", "POINTCLOUD", "VOLUME"}


def distant_world(scene, depsgraph, lmax):
    """(coefficients (K, 3), reason) when the render holds no geometry, so probes see only the world and
    unshadowed lamps and need no render; (None, reason) otherwise. ``reason`` is a sentence for the report."""
    collections = blender_lamps.render_collections(scene)
    with blender_lamps.render_evaluation(depsgraph):  # what renders, viewport-hidden objects included
        for instance in depsgraph.object_instances:
            obj = instance.object
            if obj.type in _SCENE_GEOMETRY_TYPES and blender_lamps.instance_renders(depsgraph, instance, collections):
                return None, f"the render holds geometry ('{obj.name}'), which occludes and reflects light"
    try:
        light = read_world(compat.rendered_world(scene, depsgraph.view_layer))
    except SHProbesError as error:
        return None, f"the world cannot be projected analytically: {error}"
    return light.coefficients(lmax), f"no geometry: only the world ({light.summary}) and lamps light the volume"


class SH_PROBES_OT_project_world(bpy.types.Operator):
    """Project the world's environment (or an image or cube-map folder) into SH without rendering, as a one-probe
    volume at the 3D cursor"""

    bl_idname = "sh_probes.project_world"
    bl_label = "Project World to SH"
    bl_options = {'REGISTER', 'UNDO'}

    source: EnumProperty(
        name="Source",
        items=(
            ('WORLD', "Scene World", "The scene world's Background: colour, Environment Texture, Mapping and strength"),
            ('IMAGE', "Equirect Image", "An equirectangular panorama file (EXR, HDR, ...), +X at its centre, Z up"),
            ('CUBEMAP', "Cube-Map Folder", "A folder of six faces px, nx, py, ny, pz, nz (any image extension), each "
                                           "what a 90 degree camera sees along that axis with Z up (+-Z: see docs)"),
        ),
        default='WORLD',
    )
    filepath: StringProperty(name="Path", subtype='FILE_PATH', description="Image file or cube-map folder")
    lmax: IntProperty(name="SH Order", min=0, max=32, soft_max=8, default=BakeSettings().lmax,
                      description="Highest SH band of the projection")
    location: FloatVectorProperty(name="Location", size=3, subtype='TRANSLATION', unit='LENGTH',
                                  description="Where the probe's volume is placed, the 3D cursor unless set (distant "
                                              "light is the same everywhere; the box only bounds the preview)")

    @classmethod
    def poll(cls, context):
        return operators.poll_can_add_object(cls, context)

    def execute(self, context):
        given = self.properties.is_property_set("location")
        location = tuple(self.location if given else context.scene.cursor.location)
        try:
            volume = world_volume(self.source, self.lmax, context.scene.world, bpy.path.abspath(self.filepath),
                                  location)
        except SHProbesError as error:
            self.report({'ERROR'}, str(error))
            return {'CANCELLED'}
        obj = operators.new_volume_object(context, WORLD_PROBE_NAME, Matrix.Translation(location),
                                          BakeSettings.from_dict(volume.settings))
        props.store_volume(obj, volume, bake_time=0.0)
        self.report({'INFO'}, f"Projected {volume.metadata.get('light') or self.source.lower()} into "
                              f"{obj.name} (order {self.lmax})")
        return {'FINISHED'}


classes = (SH_PROBES_OT_project_world,)
