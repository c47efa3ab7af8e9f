"""bpy-free data of the preview node group (blender/preview_graph.py): the atlases its lookups read and
the SH basis written as polynomials in the normal. See docs/preview.md, "Atlas layout".

Tile column ``c`` of an atlas holds one RGB quantity (a coefficient, a gradient component, or three lamps'
visibility), tile row ``z`` one z-slice of nx by ny texels inside a border of edge copies. The node group
reads it with closest-texel lookups at texel centres and blends the 8 corner nodes itself. A volume whose
lamp visibility grid is finer than its probe grid (visibility_grid.py) keeps the visibility in an atlas of
its own, laid out the same way at the fine grid's resolution.
"""

import numpy as np

from . import sh, validity
from .errors import SHProbesError

__all__ = ["PREVIEW_LMAX", "MAX_ATLAS_SIDE", "TILE_BORDER", "BASIS_POLYNOMIALS", "AtlasLayout", "atlas_layout",
           "atlas_pixels", "visibility_layout", "visibility_atlas_pixels", "grid_gradients", "basis_weights",
           "preview_bands", "omitted_bands", "preview_coefficients", "preview_coefficient_count", "polynomial_values"]

PREVIEW_LMAX = 4  # highest band the node tree evaluates: with band 5's zero lobe, exact up to order 5
MAX_ATLAS_SIDE = 16384  # common GPU texture limit
TILE_BORDER = 1  # texels of edge copies around each tile: a cell's upper corner always lies in its tile


class AtlasLayout:
    """Where each quantity sits in a volume's atlas.

    ``columns`` names the tile columns left to right: ``("c", k)`` the k-th previewed coefficient
    (``preview_coefficients``), ``("d", k)`` its gradient offset c - h . u_i, ``("g", axis, k)`` h, half its
    gradient along grid axis 0, 1 or 2, ``("vis", t)`` the visibility of lamps 3t, 3t+1, 3t+2 in R, G, B, and,
    for a volume with relocated probes, ``("side", "q")`` and ``("side", "b")`` (in R) the planes of their
    side factors (``validity.side_planes``). ``resolution`` is the lattice of the tiles: the probes', or the
    visibility grid's nodes.
    """

    def __init__(self, resolution, coefficient_count, with_gradients, lamp_count, relocated=False):
        self.resolution = tuple(int(n) for n in resolution)
        self.coefficient_count = coefficient_count
        self.with_gradients = with_gradients
        self.relocated = relocated
        columns = [("c", k) for k in range(coefficient_count)]
        if with_gradients:
            columns += [("d", k) for k in range(coefficient_count)]
            columns += [("g", axis, k) for axis in range(3) for k in range(coefficient_count)]
        columns += [("vis", tile) for tile in range((lamp_count + 2) // 3)]
        if relocated:
            columns += [("side", "q"), ("side", "b")]
        self.columns = tuple(columns)
        self._column_of = {name: number for number, name in enumerate(self.columns)}

    @property
    def tile_size(self):
        """(width, height) in texels of one tile, its border included."""
        return self.resolution[0] + 2 * TILE_BORDER, self.resolution[1] + 2 * TILE_BORDER

    @property
    def width(self):
        return self.tile_size[0] * len(self.columns)

    @property
    def height(self):
        return self.tile_size[1] * self.resolution[2]

    @property
    def fits(self):
        """Whether the atlas is within the MAX_ATLAS_SIDE texels a GPU can sample along each side."""
        return max(self.width, self.height) <= MAX_ATLAS_SIDE

    def column(self, name):
        return self._column_of[name]


def preview_bands(lmax, preview_lmax=PREVIEW_LMAX):
    """Bands the preview of an order-``lmax`` volume evaluates: those up to min(lmax, ``preview_lmax``)
    whose cosine-lobe factor is not zero (odd bands above 1 contribute exactly nothing to irradiance)."""
    lobe = sh.cosine_lobe(min(lmax, preview_lmax))
    return tuple(int(band) for band in np.flatnonzero(lobe))


def omitted_bands(lmax, preview_lmax=PREVIEW_LMAX):
    """Bands of an order-``lmax`` volume that add to its irradiance but that its preview leaves out."""
    lobe = sh.cosine_lobe(lmax)
    return tuple(band for band in range(preview_lmax + 1, lmax + 1) if lobe[band] != 0.0)


def preview_coefficients(lmax, preview_lmax=PREVIEW_LMAX):
    """Flat SH indices (increasing) of the coefficients the preview evaluates (``preview_bands``)."""
    bands = preview_bands(lmax, preview_lmax)
    return np.flatnonzero(np.isin(sh.degree_order(bands[-1])[0], bands))


def preview_coefficient_count(volume, preview_lmax=PREVIEW_LMAX):
    """How many coefficients the preview of ``volume`` evaluates."""
    return len(preview_coefficients(volume.lmax, preview_lmax))


def _refined(volume):
    return tuple(volume.visibility_refinement) != (1, 1, 1)


def atlas_layout(volume, preview_lmax=PREVIEW_LMAX):
    """The AtlasLayout of ``volume`` (a ProbeVolume): the previewed coefficients, gradients if baked, and the
    lamps' visibility unless it has an atlas of its own (``visibility_layout``)."""
    return AtlasLayout(volume.resolution, preview_coefficient_count(volume, preview_lmax),
                       volume.gradients is not None, 0 if _refined(volume) else len(volume.lamps), volume.relocated)


def visibility_layout(volume):
    """The AtlasLayout of the lamps' visibility on a grid finer than the probes' (visibility tiles only, at
    ``volume.visibility_resolution``); None at refinement 1 (it is in the main atlas) or without lamps."""
    if not _refined(volume) or not volume.lamps:
        return None
    return AtlasLayout(volume.visibility_resolution, 0, False, len(volume.lamps))


def grid_gradients(volume):
    """Gradients per grid unit, (nx, ny, nz, 3, K, 3) float64: g_grid[a] = sum_b M[b, a] g_world[b],
    M the linear part of world_from_grid, so that g_grid . du = g_world . dx."""
    linear = volume.world_from_grid[:3, :3]
    return np.einsum("ba,xyzbkc->xyzakc", linear, volume.gradients.astype(np.float64))


def atlas_pixels(volume, preview_lmax=PREVIEW_LMAX):
    """The atlas of ``volume`` as (layout, pixels (height, width, 4) float32), rows bottom to top."""
    layout = atlas_layout(volume, preview_lmax)
    _check_size(layout, "use fewer probes, or preview without band 4 or with a lower SH order")
    count = layout.coefficient_count
    previewed = preview_coefficients(volume.lmax, preview_lmax)
    tiles = {}  # column -> (nx, ny, nz, 3)
    coefficients = volume.coefficients[..., previewed, :].astype(np.float64)
    for k in range(count):
        tiles[("c", k)] = coefficients[..., k, :]
    if layout.with_gradients:
        half_gradients = 0.5 * grid_gradients(volume)[..., previewed, :]
        probe_grid = np.moveaxis(np.indices(layout.resolution, dtype=np.float64), 0, -1)
        offsets = coefficients - np.einsum("xyza,xyzakc->xyzkc", probe_grid, half_gradients)
        for k in range(count):
            tiles[("d", k)] = offsets[..., k, :]
            for axis in range(3):
                tiles[("g", axis, k)] = half_gradients[..., axis, k, :]
    tiles.update(_visibility_tiles(layout, volume.lamp_visibility))
    if layout.relocated:
        covectors, offsets = validity.side_planes(volume.relocation, volume.world_from_grid)
        tiles[("side", "q")] = covectors
        tiles[("side", "b")] = np.stack([offsets, np.zeros_like(offsets), np.zeros_like(offsets)], axis=-1)
    return layout, _pack(layout, tiles)


def visibility_atlas_pixels(volume):
    """The visibility atlas of ``volume`` as (layout, pixels) like ``atlas_pixels``, or None where the
    visibility sits in the main atlas (``visibility_layout``)."""
    layout = visibility_layout(volume)
    if layout is None:
        return None
    _check_size(layout, "use a lower visibility refinement (along z above all) or fewer probes")
    return layout, _pack(layout, _visibility_tiles(layout, volume.lamp_visibility))


def _check_size(layout, advice):
    if not layout.fits:
        raise SHProbesError(
            f"the preview atlas of a {' x '.join(map(str, layout.resolution))} lattice would be {layout.width} x "
            f"{layout.height} texels, over the {MAX_ATLAS_SIDE} a GPU can sample: {advice}"
        )


def _visibility_tiles(layout, lamp_visibility):
    """The ``("vis", t)`` tiles of ``layout``: lamps 3t..3t+2 of ``lamp_visibility`` (L, mx, my, mz) in R, G, B."""
    visibility = np.asarray(lamp_visibility, dtype=np.float64)
    tiles = {}
    for name in layout.columns:
        if name[0] == "vis":
            tile = np.zeros(layout.resolution + (3,))
            group = visibility[3 * name[1]:3 * name[1] + 3]
            tile[..., :len(group)] = np.moveaxis(group, 0, -1)
            tiles[name] = tile
    return tiles


def _pack(layout, tiles):
    """Pixels (height, width, 4) float32 of ``layout`` holding ``tiles`` (column name -> (nx, ny, nz, 3))."""
    nz = layout.resolution[2]
    tile_width, tile_height = layout.tile_size
    pixels = np.zeros((layout.height, layout.width, 4), dtype=np.float32)
    pixels[..., 3] = 1.0
    for name, tile in tiles.items():
        column = layout.column(name)
        # Tile (column c, row z) holds slice z, node (i, j) at texel (c * tile_width + B + i, z * tile_height + B + j),
        # inside a border of B copies of the edge texels.
        slices = np.transpose(tile, (2, 1, 0, 3))  # (nz, ny, nx, 3)
        bordered = np.pad(slices, ((0, 0), (TILE_BORDER,) * 2, (TILE_BORDER,) * 2, (0, 0)), mode="edge")
        pixels[:, column * tile_width:(column + 1) * tile_width, :3] = bordered.reshape(nz * tile_height, tile_width, 3)
    return pixels


# Polynomials in the unit normal (x, y, z), each a sum of coefficient * product of axes (() is the constant 1):
# the first 1, 4 and 9 span bands 0, 0-1 and 0-2 on the sphere, all 18 bands 0-2 and 4 (quartic monomials,
# two or three per parity class of the axes, that with the lower ones span band 4; band 3 is not previewed).
BASIS_POLYNOMIALS = (
    ((1.0, ()),),
    ((1.0, (1,)),),
    ((1.0, (2,)),),
    ((1.0, (0,)),),
    ((1.0, (0, 1)),),
    ((1.0, (1, 2)),),
    ((1.0, (2, 2)),),
    ((1.0, (0, 2)),),
    ((1.0, (0, 0)), (-1.0, (1, 1))),
    ((1.0, (0, 0, 1, 1)),),
    ((1.0, (0, 0, 2, 2)),),
    ((1.0, (1, 1, 2, 2)),),
    ((1.0, (0, 0, 0, 1)),),
    ((1.0, (0, 1, 2, 2)),),
    ((1.0, (0, 0, 0, 2)),),
    ((1.0, (0, 1, 1, 2)),),
    ((1.0, (1, 1, 1, 2)),),
    ((1.0, (0, 0, 1, 2)),),
)


def polynomial_values(directions, polynomial):
    """Values (N,) of one of BASIS_POLYNOMIALS at unit ``directions`` (N, 3)."""
    return sum(weight * np.prod(directions[:, list(axes)], axis=1) for weight, axes in polynomial)


def basis_weights(lmax, preview_lmax=PREVIEW_LMAX):
    """Y_k(n) = sum_j weights[i, j] * polynomial_j(n) for the previewed coefficients k = preview_coefficients[i]
    of an order-``lmax`` volume, weights (K, K) over the first K of BASIS_POLYNOMIALS.

    Solved from ``sh.evaluate`` on the sphere, so the node tree follows the one SH convention by
    construction; entries below 1e-12 (rounding of an exact zero) are dropped.
    """
    indices = preview_coefficients(lmax, preview_lmax)
    count = len(indices)
    directions = np.random.default_rng(0).standard_normal((4 * count, 3))  # any generic set: the fit is exact
    directions /= np.linalg.norm(directions, axis=1, keepdims=True)
    design = np.stack([polynomial_values(directions, p) for p in BASIS_POLYNOMIALS[:count]], axis=1)
    basis = sh.evaluate(directions, min(lmax, preview_lmax))[:, indices]
    weights = np.linalg.lstsq(design, basis, rcond=None)[0].T
    weights[np.abs(weights) < 1e-12] = 0.0
    return weights
