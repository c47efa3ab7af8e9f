"""The preview's shader node group: per shading point what ``ProbeVolume.irradiance`` computes.

``build_preview(volume, name)`` creates (or rebuilds in place) the node group "SH Probes Preview: <name>":
the trilinear blend of the probes' first-order Taylor expansions (half steps inside the lattice, whole ones
beyond), clamped as the volume clamps, convolved with the cosine lobe, plus every on-the-fly lamp times its
interpolated visibility. It reads the atlas of ``preview_atlas.atlas_pixels`` (docs/preview.md).

The trilinear blend is written out in the graph from 8 closest-texel fetches at the corner probes' texel
centres: GPU filtering is not exact enough (EEVEE samples 'Linear' images with mipmaps and anisotropic
filtering, not as an exact bilinear blend; docs/preview.md, "EEVEE").

Gradients use sum_i w_i (c_i + g_i . (u_t - (u_w + u_i) / 2)) = T(c - h . u_i) + (2 u_t - u_w) . T(h), T the
trilinear filter, u grid coordinates (probe (i, j, k) at (i, j, k)), u_w and u_t the point clamped to the
lattice and to the box, g the gradient in grid units and h = g / 2, so they cost lookups only. Bands 0 to
2 and 4 are evaluated (``preview_atlas.preview_bands``: band 3's and 5's cosine-lobe factors are 0); a volume
of order 6 or more is previewed with those bands.

Two inner groups per volume, "SH Probes Lookup: <name>" (one trilinear lookup) and "SH Probes
Coefficient: <name>" (one interpolated coefficient), keep the main group small, and so fast to build. A
visibility grid finer than the probes' has its own atlas image and lookup group ("SH Probes Visibility:
<name>", "SH Probes Visibility Lookup: <name>"), addressed at the fine grid coordinate
v = k u + (k - 1) / 2 (``visibility_grid.fine_from_grid``) moved to the surface's open side
(``visibility_grid.open_side_coordinates``) and clamped to the fine lattice.
"""

import math

import bpy
import numpy as np

from .. import sh, validity
from ..preview_atlas import (
    BASIS_POLYNOMIALS,
    PREVIEW_LMAX,
    TILE_BORDER,
    atlas_pixels,
    basis_weights,
    omitted_bands,
    preview_bands,
    preview_coefficients,
    visibility_atlas_pixels,
)
from .node_builder import NodeBuilder
from .preview_lamps import lamp_irradiance

__all__ = ["PREVIEW_PREFIX", "ATLAS_PREFIX", "POSITION_UNSET", "preview_name", "build_preview"]

PREVIEW_PREFIX = "SH Probes Preview: "
ATLAS_PREFIX = "SH Probes Atlas: "
LOOKUP_PREFIX = "SH Probes Lookup: "
COEFFICIENT_PREFIX = "SH Probes Coefficient: "
VISIBILITY_PREFIX = "SH Probes Visibility: "
VISIBILITY_LOOKUP_PREFIX = "SH Probes Visibility Lookup: "

# An unlinked Normal input is (0, 0, 0) and an unlinked Position input this far away: shader node
# groups have no "use the shading normal / position when unlinked" default, so the group detects these.
POSITION_UNSET = 1.0e30


def _store_atlas(name, pixels):
    """Create or refill the packed, non-colour float32 image ``name`` with ``pixels`` (H, W, 4)."""
    height, width = pixels.shape[:2]
    image = bpy.data.images.get(name)
    if image is not None and tuple(image.size) != (width, height):
        bpy.data.images.remove(image)
        image = None
    if image is None:
        image = bpy.data.images.new(name, width, height, alpha=True, float_buffer=True)
    image.colorspace_settings.name = "Non-Color"
    image.alpha_mode = "CHANNEL_PACKED"  # alpha is unused: never premultiply the coefficients
    image.use_half_precision = False
    image.file_format = "OPEN_EXR"  # packed as 32-bit EXR: the coefficients survive save and reload
    image.pixels.foreach_set(np.ascontiguousarray(pixels, dtype=np.float32).ravel())
    image.pack()
    return image


def preview_name(volume_object_name):
    """Name of the node group (and preview material) of the volume object ``volume_object_name``."""
    return PREVIEW_PREFIX + volume_object_name


_PREVIEW_SOCKETS = (
    ("INPUT", "Normal", "NodeSocketVector", "Surface normal, world space (unlinked: the shading normal)"),
    ("INPUT", "Position", "NodeSocketVector", "Shading point, world space (unlinked: the world position)"),
    ("INPUT", "Albedo", "NodeSocketColor", "Diffuse reflectance multiplied into the Diffuse output"),
    ("INPUT", "Use Gradients", "NodeSocketBool",
     "Blend the probes' first-order Taylor expansions instead of their plain coefficients"),
    ("INPUT", "Exposure", "NodeSocketFloat", "Brightness in stops: both outputs are scaled by 2^Exposure"),
    ("OUTPUT", "Irradiance", "NodeSocketColor", "Irradiance E (W/m^2 in Cycles units) at the shading point"),
    ("OUTPUT", "Diffuse", "NodeSocketColor",
     "Albedo * max(E, 0) / pi: the radiance of a Lambertian surface (never negative, as EEVEE's film shows it)"),
)
_PREVIEW_DEFAULTS = {"Normal": (0.0, 0.0, 0.0), "Position": (POSITION_UNSET,) * 3, "Albedo": (1.0, 1.0, 1.0, 1.0),
                     "Use Gradients": True, "Exposure": 0.0}

# The two inner groups of a preview (see _lookup_group and _coefficient_group). Each node or link added to
# a tree costs time proportional to that tree's size, so one flat graph of ~500 nodes took seconds to build.
_TEXEL_SOCKET = ("INPUT", "Texel", "NodeSocketVector",
                 "Atlas texel coordinates (not normalised) of the centre of the lower corner probe, tile column 0")
_AFTER_SOCKET = ("INPUT", "After", "NodeSocketVector", "Fetch only once this is computed (orders Cycles' evaluation)")
# How a lookup weighs its 8 corners: by the point's fractions in its cell (trilinear), or, in a volume with
# relocated probes, by 8 weights computed in the main group (corner di + 2 dj + 4 dk; float sockets, so the
# lookup needs no node to split them).
_FRACTION_SOCKETS = (
    ("INPUT", "Fraction", "NodeSocketVector", "Trilinear weights: the point's position in its cell, 0 to 1 per axis"),
)
_WEIGHT_NAMES = tuple(f"Weight {corner}" for corner in range(8))
_WEIGHT_SOCKETS = tuple(("INPUT", name, "NodeSocketFloat", f"Weight of corner {corner} (di + 2 dj + 4 dk)")
                        for corner, name in enumerate(_WEIGHT_NAMES))


def _corner_sockets(weighted):
    return (_TEXEL_SOCKET,) + (_WEIGHT_SOCKETS if weighted else _FRACTION_SOCKETS) + (_AFTER_SOCKET,)


def _lookup_sockets(weighted):
    return _corner_sockets(weighted) + (
        ("INPUT", "Column", "NodeSocketFloat", "Tile column of the quantity"),
        ("OUTPUT", "Value", "NodeSocketVector", "Trilinearly filtered RGB"),
    )


def _coefficient_sockets(weighted):
    return _corner_sockets(weighted) + (
        ("INPUT", "Index", "NodeSocketFloat", "Coefficient index k"),
        ("INPUT", "Taylor", "NodeSocketVector", "2 u_taylor - u_weights: grid coordinates the half gradients step to"),
        ("INPUT", "Use Gradients", "NodeSocketFloat", "1: Taylor expansion, 0: plain coefficient"),
        ("OUTPUT", "Value", "NodeSocketVector", "Interpolated RGB coefficient k"),
    )


def _interface(tree, wanted, defaults=None):
    """Create the group's sockets once; a rebuild keeps them, so materials stay linked.

    ``wanted``: (in_out, name, socket type, description) per socket; ``defaults``: name -> default value.
    Inputs with a default of the unlinked kind (Normal, Position) hide their value."""
    present = [(item.in_out, item.name, item.socket_type) for item in tree.interface.items_tree
               if item.item_type == "SOCKET"]
    if present == [entry[:3] for entry in wanted]:
        return
    tree.interface.clear()
    for in_out, name, socket_type, description in wanted:
        socket = tree.interface.new_socket(name, in_out=in_out, socket_type=socket_type)
        socket.description = description
    sockets = {item.name: item for item in tree.interface.items_tree if item.in_out == "INPUT"}
    for name, value in (defaults or {}).items():
        sockets[name].default_value = value
        sockets[name].hide_value = name in ("Normal", "Position")


def _group_tree(name, wanted, defaults=None):
    """The shader node group ``name`` with the sockets ``wanted``, emptied for a (re)build."""
    tree = bpy.data.node_groups.get(name)
    if tree is None or tree.bl_idname != "ShaderNodeTree":
        tree = bpy.data.node_groups.new(name, "ShaderNodeTree")
    _interface(tree, wanted, defaults)
    tree.nodes.clear()
    return tree


def build_preview(volume, volume_object_name, preview_lmax=PREVIEW_LMAX):
    """Create or rebuild in place the preview node group of ``volume`` (a ProbeVolume); returns it.

    The group, its inner groups and its atlas images are named after ``volume_object_name``; materials
    that use the group keep working after a rebuild. Bands above ``preview_lmax`` (at most PREVIEW_LMAX)
    are not previewed (the group's description and a frame label say so).
    """
    name = preview_name(volume_object_name)
    tree = _group_tree(name, _PREVIEW_SOCKETS, _PREVIEW_DEFAULTS)  # emptied first: its inner groups have no user
    layout, pixels = atlas_pixels(volume, preview_lmax)
    fine = visibility_atlas_pixels(volume)
    image = _store_atlas(ATLAS_PREFIX + volume_object_name, pixels)
    lookup = _lookup_group(LOOKUP_PREFIX + volume_object_name, image, layout, layout.relocated)
    coefficient = _coefficient_group(COEFFICIENT_PREFIX + volume_object_name, lookup, layout, layout.relocated)
    visibility = (layout, lookup)
    if fine is None:  # at refinement 1 the visibility sits in the main atlas: drop a finer one's datablocks
        _remove(bpy.data.node_groups, VISIBILITY_LOOKUP_PREFIX + volume_object_name)
        _remove(bpy.data.images, VISIBILITY_PREFIX + volume_object_name)
    else:
        fine_image = _store_atlas(VISIBILITY_PREFIX + volume_object_name, fine[1])
        visibility = (fine[0], _lookup_group(VISIBILITY_LOOKUP_PREFIX + volume_object_name, fine_image, fine[0]))
    _build_graph(tree, volume, (layout, image), coefficient, visibility, preview_lmax)
    bands = preview_bands(volume.lmax, preview_lmax)
    note = f"SH bands {', '.join(map(str, bands))} of a volume of order {volume.lmax}"
    omitted = omitted_bands(volume.lmax, preview_lmax)
    if omitted:
        note += f"; bands not previewed: {', '.join(map(str, omitted))}"
    elif volume.lmax > bands[-1]:
        note += f" (bands above {bands[-1]} add no irradiance)"
    tree.description = f"Interpolated probe lighting of {volume_object_name}. {note}."
    frame = tree.nodes.new("NodeFrame")
    frame.name = frame.label = note
    frame.location = (0.0, 200.0)
    return tree


def _remove(collection, name):
    if collection.get(name) is not None:
        collection.remove(collection[name])


def _lookup_group(name, image, layout, weighted=False):
    """Group: the trilinear blend of one tile column, written out in float32 arithmetic from the 8 corner
    probes, each fetched at its texel centre with closest-texel lookups; ``weighted``: the blend of the 8
    with the weights given (``_corner_sockets``).

    GPU filtering is not used: EEVEE samples 'Linear' images with mipmaps and anisotropic filtering, off
    the bilinear ramp by up to a tenth of the step between two texels, which broke the blend at cell and slice
    boundaries (docs/preview.md, "EEVEE")."""
    tree = _group_tree(name, _lookup_sockets(weighted))
    nodes = NodeBuilder(tree)
    group_in = nodes.node("NodeGroupInput").outputs
    nodes.stage = 1
    column = nodes.math("MULTIPLY", group_in["Column"], float(layout.tile_size[0]))
    texel = nodes.vector("ADD", nodes.after(group_in["After"], group_in["Texel"]), nodes.combine(column, 0.0, 0.0))
    corners = _corner_texels(nodes, image, layout, texel)
    nodes.stage = 4
    if weighted:  # a multiply-add per corner after the first (a float input reads as (w, w, w)): 8 nodes
        weights = [group_in[name] for name in _WEIGHT_NAMES]
        value = None
        for di, dj, dk in corners:
            weight, colour = weights[di + 2 * dj + 4 * dk], corners[di, dj, dk]
            value = (nodes.vector("SCALE", colour, scale=weight) if value is None
                     else nodes.vector("MULTIPLY_ADD", colour, weight, value))
    else:
        fraction = nodes.separate(group_in["Fraction"])
        along_x = {(dj, dk): nodes.mix(corners[0, dj, dk], corners[1, dj, dk], fraction[0])
                   for dj in (0, 1) for dk in (0, 1)}
        nodes.stage = 5
        along_y = {dk: nodes.mix(along_x[0, dk], along_x[1, dk], fraction[1]) for dk in (0, 1)}
        nodes.stage = 6
        value = nodes.mix(along_y[0], along_y[1], fraction[2])
    nodes.stage = 7
    nodes.feed(nodes.node("NodeGroupOutput").inputs["Value"], value)
    return tree


def _corner_texels(nodes, image, layout, texel):
    """The 8 corner texels {(di, dj, dk): colour socket} of ``image`` around ``texel``, the lower corner's
    texel centre in the wanted tile column."""
    scale = (1.0 / layout.width, 1.0 / layout.height, 0.0)
    corners = {}
    for dk in (0, 1):
        for dj in (0, 1):
            for di in (0, 1):
                nodes.stage = 2
                offset = (di * scale[0], (dj + dk * layout.tile_size[1]) * scale[1], 0.0)
                uv = nodes.vector("MULTIPLY_ADD", texel, scale, offset)
                nodes.stage = 3
                corners[di, dj, dk] = nodes.texel(image, uv)
    return corners


def _coefficient_group(name, lookup, layout, weighted=False):
    """Group: coefficient k at the shading point, mix(T(c_k), T(d_k) + Taylor . T(g_k), Use Gradients), T the
    blend of ``lookup`` (by fractions, or ``weighted``).

    Column ``("q", k)`` of a quantity q is its column of k = 0 plus k (AtlasLayout lays them out so)."""
    tree = _group_tree(name, _coefficient_sockets(weighted))
    nodes = NodeBuilder(tree)
    group_in = nodes.node("NodeGroupInput").outputs
    corner_inputs = {entry[1]: group_in[entry[1]] for entry in _corner_sockets(weighted)}

    def fetch(first_column):
        nodes.stage = 1
        column = nodes.math("ADD", group_in["Index"], float(layout.column(first_column)))
        nodes.stage = 2
        return nodes.group(lookup, Column=column, **corner_inputs)["Value"]

    value = fetch(("c", 0))
    if layout.with_gradients:
        taylor = nodes.separate(group_in["Taylor"])
        nodes.stage = 3
        expanded = nodes.vector("ADD", fetch(("d", 0)), nodes.weighted_sum(
            (taylor[axis], fetch(("g", axis, 0))) for axis in range(3)))
        nodes.stage = 4
        value = nodes.mix(value, expanded, group_in["Use Gradients"])
    nodes.stage = 5
    nodes.feed(nodes.node("NodeGroupOutput").inputs["Value"], value)
    return tree


def _build_graph(tree, volume, atlas, coefficient, visibility, preview_lmax):
    """The main group. ``atlas``: (layout, image) of the main atlas; ``visibility``: (layout, lookup group)
    of the lamps' visibility tiles, the main atlas's own or the finer grid's."""
    layout, image = atlas
    nodes = NodeBuilder(tree)
    group_in = nodes.node("NodeGroupInput").outputs
    geometry = nodes.node("ShaderNodeNewGeometry").outputs

    nodes.stage = 1
    unset_normal = nodes.math("LESS_THAN", nodes.vector("LENGTH", group_in["Normal"]), 1e-20)
    normal = nodes.vector("NORMALIZE", nodes.vector("ADD", group_in["Normal"],
                                                    nodes.vector("SCALE", geometry["Normal"], scale=unset_normal)))
    unset_position = nodes.math("GREATER_THAN", nodes.separate(group_in["Position"])[0], 0.5 * POSITION_UNSET)
    set_position = nodes.math("SUBTRACT", 1.0, unset_position)
    position = nodes.vector("ADD", nodes.vector("SCALE", group_in["Position"], scale=set_position),
                            nodes.vector("SCALE", geometry["Position"], scale=unset_position))

    # Grid coordinates: interpolation weights clamp to the outer probes, the Taylor point to the box faces
    # (half a cell further), exactly as ProbeVolume.sample does; the half gradients step to 2 u_taylor - u_weights.
    nodes.stage = 2
    grid_from_world = volume.grid_from_world
    grid, taylor, unclamped = [], [], []
    for axis, count in enumerate(layout.resolution):
        row = tuple(float(v) for v in grid_from_world[axis, :3])
        coordinate = nodes.math("ADD", nodes.vector("DOT_PRODUCT", position, row), float(grid_from_world[axis, 3]))
        unclamped.append(coordinate)
        grid.append(nodes.clamp(coordinate, 0.0, count - 1.0))
        taylor.append(nodes.math("MULTIPLY_ADD", nodes.clamp(coordinate, -0.5, count - 0.5), 2.0,
                                 nodes.math("MULTIPLY", grid[-1], -1.0)))
    corners = _corner_coordinates(nodes, layout, grid)
    sh_corners = corners
    if layout.relocated:  # weights for both lookups: by side for the SH, trilinear for the lamps' visibility
        trilinear = _trilinear_weights(nodes, corners["Fraction"])
        sh_corners = {"Texel": corners["Texel"],
                      **_side_weights(nodes, layout, image, corners["Texel"], nodes.combine(*unclamped), trilinear)}
        corners = {"Texel": corners["Texel"], **_weight_inputs(trilinear)}
    taylor = nodes.combine(*taylor)

    # Each term is accumulated before the next one's lookups start (the After inputs): Cycles' SVM has a
    # 255-float stack, and without that order it may fetch every texture first and hold them all.
    nodes.stage = 8
    weights = _irradiance_weights(nodes, normal, volume.lmax, preview_lmax)
    irradiance = None
    for k, weight in enumerate(weights):
        value = nodes.group(coefficient, Index=float(k), Taylor=taylor, After=irradiance,
                            **{"Use Gradients": group_in["Use Gradients"]}, **sh_corners)["Value"]
        term = nodes.vector("SCALE", value, scale=weight)
        irradiance = term if irradiance is None else nodes.vector("ADD", irradiance, term)

    visibility_layout, visibility_lookup = visibility
    if visibility_layout is not layout and volume.lamps:
        # Fine grid coordinates v = k u + (k - 1) / 2 of the unclamped u, moved to the open side of the surface
        # (visibility_grid.open_side_coordinates) and clamped to the fine lattice, computed once the
        # coefficients are summed: they are not held on Cycles' stack through the sum.
        delayed = nodes.after(irradiance, position)
        rows = [tuple(float(k * v) for v in grid_from_world[axis, :3])
                for axis, k in enumerate(volume.visibility_refinement)]
        turned = nodes.after(irradiance, normal)
        along = [nodes.vector("DOT_PRODUCT", turned, row) for row in rows]
        sizes = [nodes.math("ABSOLUTE", component) for component in along]
        largest = nodes.math("MAXIMUM", nodes.math("MAXIMUM", sizes[0], sizes[1]), sizes[2])
        fine = []
        for axis, (count, k) in enumerate(zip(visibility_layout.resolution, volume.visibility_refinement)):
            offset = float(k * grid_from_world[axis, 3] + 0.5 * (k - 1))
            coordinate = nodes.math("ADD", nodes.vector("DOT_PRODUCT", delayed, rows[axis]), offset)
            below = nodes.math("FLOOR", coordinate)
            layer = nodes.math("MULTIPLY_ADD", nodes.math("SUBTRACT", nodes.math("CEIL", coordinate), below),
                               nodes.math("GREATER_THAN", along[axis], 0.0), below)
            moved = nodes.math("MULTIPLY_ADD", nodes.math("DIVIDE", sizes[axis], largest),
                               nodes.math("SUBTRACT", layer, coordinate), coordinate)
            fine.append(nodes.clamp(moved, 0.0, count - 1.0))
        corners = _corner_coordinates(nodes, visibility_layout, fine)

    nodes.stage = 12
    for number, lamp in enumerate(volume.lamps):
        if number % 3 == 0:
            column = float(visibility_layout.column(("vis", number // 3)))
            visibility = nodes.separate(nodes.group(visibility_lookup, Column=column,
                                                    After=irradiance, **corners)["Value"])
        lit = lamp_irradiance(nodes, lamp, nodes.after(irradiance, position), normal)
        irradiance = nodes.vector("ADD", irradiance, nodes.vector("SCALE", lit, scale=visibility[number % 3]))

    nodes.stage = 14
    irradiance = nodes.vector("SCALE", irradiance, scale=nodes.math("POWER", 2.0, group_in["Exposure"]))
    # SH ringing can make E slightly negative; EEVEE's film drops negative emission, so both engines show 0.
    shown = nodes.vector("MAXIMUM", irradiance, (0.0, 0.0, 0.0))
    diffuse = nodes.vector("SCALE", nodes.vector("MULTIPLY", shown, group_in["Albedo"]), scale=1.0 / math.pi)
    group_out = nodes.node("NodeGroupOutput").inputs
    nodes.feed(group_out["Irradiance"], irradiance)
    nodes.feed(group_out["Diffuse"], diffuse)


def _corner_coordinates(nodes, layout, grid):
    """Inputs Texel and Fraction of the inner groups at grid coordinates ``grid`` (three float sockets,
    clamped to the outer probes): the lower corner probe (i, j, k) of the point's cell, at most n - 2 so
    its upper neighbour is a probe too (or, for a single probe along an axis, weighted 0), addressed as its
    texel centre in tile column 0, and the point's fractions in the cell."""
    nodes.stage = 3
    lower, fraction = [], []
    for axis, count in enumerate(layout.resolution):
        corner = nodes.math("MINIMUM", nodes.math("FLOOR", grid[axis]), float(count - 2)) if count > 1 else 0.0
        lower.append(corner)
        fraction.append(nodes.math("SUBTRACT", grid[axis], corner) if count > 1 else 0.0)
    # Probe (i, j, k) sits at texel (B + i, k * tile_height + B + j) of column 0; + 0.5 addresses its centre.
    row = nodes.math("ADD", lower[1], TILE_BORDER + 0.5)
    if layout.resolution[2] > 1:
        row = nodes.math("MULTIPLY_ADD", lower[2], float(layout.tile_size[1]), row)
    column = nodes.math("ADD", lower[0], TILE_BORDER + 0.5) if layout.resolution[0] > 1 else TILE_BORDER + 0.5
    return {"Texel": nodes.combine(column, row, 0.0), "Fraction": nodes.combine(*fraction)}


def _trilinear_weights(nodes, fraction):
    """The 8 trilinear weights [corner di + 2 dj + 4 dk] of the fractions socket ``fraction``."""
    nodes.stage = 4
    f = nodes.separate(fraction)
    factors = [(nodes.math("SUBTRACT", 1.0, f[axis]), f[axis]) for axis in range(3)]
    planar = {(di, dj): nodes.math("MULTIPLY", factors[0][di], factors[1][dj]) for dj in (0, 1) for di in (0, 1)}
    return [nodes.math("MULTIPLY", planar[di, dj], factors[2][dk]) for dk in (0, 1) for dj in (0, 1) for di in (0, 1)]


def _weight_inputs(weights):
    """The lookups' weight inputs (``_WEIGHT_NAMES``) holding the 8 ``weights``."""
    return dict(zip(_WEIGHT_NAMES, weights, strict=True))


def _side_weights(nodes, layout, image, texel, grid, trilinear):
    """The lookups' weight inputs of a volume with relocated probes, as ``ProbeVolume.corner_weights``: each
    corner's ``trilinear`` weight times its side factor max(floor, clamp(u . q - b, 0, 1)) (planes from the
    atlas's side tiles, u the unclamped grid coordinates ``grid``), renormalised."""
    planes = {part: _corner_texels(nodes, image, layout, nodes.vector(
        "ADD", texel, (float(layout.column(("side", part)) * layout.tile_size[0]), 0.0, 0.0))) for part in ("q", "b")}
    nodes.stage = 5
    scaled = []
    for (di, dj, dk), covector in planes["q"].items():
        offset = nodes.separate(planes["b"][di, dj, dk])[0]
        along = nodes.math("SUBTRACT", nodes.vector("DOT_PRODUCT", grid, covector), offset)
        factor = nodes.math("MAXIMUM", nodes.clamp(along, 0.0, 1.0), validity.SIDE_FACTOR_FLOOR)
        scaled.append(nodes.math("MULTIPLY", trilinear[di + 2 * dj + 4 * dk], factor))
    nodes.stage = 6
    total = scaled[0]
    for weight in scaled[1:]:
        total = nodes.math("ADD", total, weight)
    return _weight_inputs([nodes.math("DIVIDE", weight, total) for weight in scaled])


def _irradiance_weights(nodes, normal, lmax, preview_lmax):
    """Sockets (or a constant for band 0) A_l Y_k(n) of the previewed coefficients k of an order-``lmax``
    volume (``preview_coefficients``): irradiance = sum_k weight_k c_k."""
    axes = nodes.separate(normal)
    indices = preview_coefficients(lmax, preview_lmax)
    products = {}  # factors -> socket: each product is one multiply onto its prefix's

    def product(factors):
        if factors not in products:
            products[factors] = (axes[factors[0]] if len(factors) == 1
                                 else nodes.math("MULTIPLY", product(factors[:-1]), axes[factors[-1]]))
        return products[factors]

    polynomials = [None]  # the constant 1
    for polynomial in BASIS_POLYNOMIALS[1:len(indices)]:
        value = None
        for coefficient, factors in polynomial:
            term = product(factors)
            if value is None:
                value = term if coefficient == 1.0 else nodes.math("MULTIPLY", term, coefficient)
            else:
                value = nodes.math("MULTIPLY_ADD", term, coefficient, value)
        polynomials.append(value)
    top = min(lmax, preview_lmax)
    lobe = sh.cosine_lobe(top)[sh.degree_order(top)[0][indices]]
    weights = []
    for i, row in enumerate(basis_weights(lmax, preview_lmax)):
        weight = 0.0
        for j in np.flatnonzero(row):  # j = 0, the constant, comes first
            scale = float(lobe[i] * row[j])
            weight = weight + scale if j == 0 else nodes.math("MULTIPLY_ADD", polynomials[j], scale, weight)
        weights.append(weight)
    return weights
