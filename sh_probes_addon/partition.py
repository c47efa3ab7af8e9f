"""Splitting a bake across machines into parts and merging the parts, bpy-free. See docs/farm.md.

Words: a *render batch* is the probes of one Cycles image; a *part* is the share of the bake one
machine runs (``BakeSettings.part``, ``bake --part I/N``).

Probes are numbered by their flat index in C order of the grid, ``flat = (i * ny + j) * nz + k``,
the order of ``ProbeVolume.coefficients.reshape(-1, K, 3)``. The grid is cut into render batches
of ``probes_per_render`` consecutive probes; render batch ``r`` is one Cycles image, always with the
same probes in the same tiles and the same seed, so a probe's result never depends on how the bake
is split. Part ``I`` of ``N`` renders the render batches ``r`` with ``r % N == I`` (round-robin):
neighbouring render batches, which tend to cost the same, go to different machines.

A part file is an ordinary ProbeVolume file holding one part: its probes outside the part are zero
and its metadata carries ``part``, ``probes`` and ``scene_hash`` (files of versions before the
rename say ``chunk`` for ``part``, in the metadata and in the settings; both are read). Steps that
need neighbouring probes (validity dilation) are skipped in a part and run by ``merge`` on the whole
grid, through the same ``apply_neighbour_steps`` a single-machine bake ends with.
"""

import math

import numpy as np

from . import validity, visibility_grid
from .errors import BakeError
from .gradients import neighbour_limited_gradients
from .settings import BakeSettings
from .volume import checked_grid_resolution

__all__ = [
    "PARTITION",
    "render_batch_count",
    "render_batches",
    "part_render_batches",
    "part_probes",
    "part_metadata",
    "part_file_name",
    "is_part",
    "apply_neighbour_steps",
    "merge",
]

# Names the partition rule in part files, so parts cut by a different rule are never mixed.
PARTITION = "round-robin-v1"

# The arrays that hold one value (or block) per probe; lamp_visibility holds each lamp's block of nodes
# (visibility_grid), kx ky kz values per lamp.
_PROBE_FIELDS = ("coefficients", "gradients", "backface_fraction", "probe_state", "relocation", "noise",
                 "lamp_visibility")

# Metadata keys that describe a part rather than the bake; a merged volume drops them. "chunk" is
# the name older versions gave "part".
_PART_KEY, _LEGACY_PART_KEY = "part", "chunk"
_PART_KEYS = (_PART_KEY, _LEGACY_PART_KEY, "probes")


def _positive_int(name, value):
    if isinstance(value, bool) or int(value) != value or value < 1:
        raise ValueError(f"{name} must be an integer >= 1, got {value!r}")
    return int(value)


def _checked_part(index, count):
    count = _positive_int("count", count)
    if isinstance(index, bool) or int(index) != index or not 0 <= index < count:
        raise ValueError(f"index must be an integer in [0, {count}), got {index!r}")
    return int(index), count


def render_batch_count(resolution, probes_per_render):
    """Number of render batches of the grid: ceil(nx * ny * nz / probes_per_render)."""
    nx, ny, nz = checked_grid_resolution(resolution)
    return -(-(nx * ny * nz) // _positive_int("probes_per_render", probes_per_render))


def render_batches(resolution, probes_per_render):
    """The fixed render batches of a grid: a list of int64 arrays of flat probe indices.

    resolution (nx, ny, nz); probes_per_render >= 1, the already resolved size (never derived from
    the part count or the machine). Batch r holds probes [r * P, min((r + 1) * P, nx * ny * nz)).
    """
    nx, ny, nz = checked_grid_resolution(resolution)
    size = _positive_int("probes_per_render", probes_per_render)
    total = nx * ny * nz
    return [np.arange(start, min(start + size, total), dtype=np.int64) for start in range(0, total, size)]


def part_render_batches(resolution, probes_per_render, index, count):
    """Render-batch numbers that part ``index`` of ``count`` renders, ascending (may be empty)."""
    index, count = _checked_part(index, count)
    return list(range(index, render_batch_count(resolution, probes_per_render), count))


def part_probes(resolution, probes_per_render, index, count):
    """Flat probe indices (int64, ascending) that part ``index`` of ``count`` covers: those of its
    render batches, i.e. the probes p with (p // probes_per_render) % count == index."""
    nx, ny, nz = checked_grid_resolution(resolution)
    total = nx * ny * nz
    size = _positive_int("probes_per_render", probes_per_render)
    starts = size * np.asarray(part_render_batches(resolution, size, index, count), dtype=np.int64)
    # Built from the part's own render batches, so the cost is its size, not the grid's.
    probes = (starts[:, None] + np.arange(min(size, total), dtype=np.int64)).ravel()
    return probes[probes < total]


def part_metadata(resolution, probes_per_render, index, count):
    """The ``part`` and ``probes`` metadata entries of part ``index`` of ``count``, to add to a part file."""
    index, count = _checked_part(index, count)
    return {
        _PART_KEY: {"index": index, "count": count},
        "probes": {
            "partition": PARTITION,
            "probes_per_render": _positive_int("probes_per_render", probes_per_render),
            "render_batches": render_batch_count(resolution, probes_per_render),
            "count": int(part_probes(resolution, probes_per_render, index, count).size),
        },
    }


def part_file_name(index, count):
    """The file name every farm integration gives part ``index`` of ``count``: chunk_0001_of_0008.exr
    (the historical name, kept so farm scripts that look for it go on working)."""
    index, count = _checked_part(index, count)
    return f"chunk_{index:04d}_of_{count:04d}.exr"


def is_part(volume):
    """True when ``volume`` holds one part of a split bake rather than a finished volume."""
    return _PART_KEY in volume.metadata or _LEGACY_PART_KEY in volume.metadata


def _part_entry(mapping):
    """The ``part`` entry of a part's metadata or settings, or the ``chunk`` entry older versions wrote."""
    return mapping[_PART_KEY] if _PART_KEY in mapping else mapping.get(_LEGACY_PART_KEY)


def _probes_entry(metadata):
    """The ``probes`` entry of a part's metadata, with the ``render_chunks`` count of older versions
    read as ``render_batches``."""
    probes = metadata.get("probes")
    if isinstance(probes, dict) and "render_chunks" in probes and "render_batches" not in probes:
        probes = {("render_batches" if key == "render_chunks" else key): value for key, value in probes.items()}
    return probes


def _probe_rows(volume, field):
    """A per-probe field of ``volume`` as (probes, values) rows in flat probe order; a row of lamp_visibility
    holds every lamp's block of nodes."""
    array = getattr(volume, field)
    if field == "lamp_visibility":
        array = np.moveaxis(visibility_grid.blocks_from_fine(array, volume.visibility_refinement), 0, 3)
    return array.reshape(int(np.prod(volume.resolution)), -1)


def _from_probe_rows(volume, field, rows):
    """Inverse of _probe_rows: ``rows`` as the field of a volume shaped like ``volume``."""
    if field == "lamp_visibility":
        blocks = rows.reshape(volume.resolution + (len(volume.lamps), math.prod(volume.visibility_refinement)))
        return visibility_grid.fine_from_blocks(np.moveaxis(blocks, 3, 0), volume.visibility_refinement)
    return rows.reshape(getattr(volume, field).shape)


def apply_neighbour_steps(volume):
    """Run the steps that read neighbouring probes on a complete grid; returns a new ProbeVolume.

    Validity dilation: probes that are neither VALID nor RELOCATED are filled from valid neighbours
    within ``settings['dilation_radius']`` cells and become DILATED (INVALID where none is in reach).
    Then the gradients are slope-limited by the neighbours (``gradients.neighbour_limited_gradients``).
    Only valid probes are sources and the limiter is a clamp, so applying it twice changes nothing. A single-machine
    bake ends with this call and ``merge`` makes it after assembling the parts: both give the same bits.
    """
    settings = BakeSettings.from_dict(volume.settings)
    valid = np.isin(volume.probe_state, (validity.VALID, validity.RELOCATED))
    coefficients, _, filled = validity.dilate(volume.coefficients, valid, settings.dilation_radius)
    probe_state = np.where(valid, volume.probe_state, np.where(filled, validity.DILATED, validity.INVALID))
    gradients = volume.gradients
    if gradients is not None:
        gradients = neighbour_limited_gradients(coefficients, gradients, volume.world_from_grid, probe_state)
    return volume.replace(coefficients=coefficients, gradients=gradients, probe_state=probe_state)


def _part_of(volume, name):
    """(index, count, probes_per_render) of a part; BakeError when ``volume`` is not a readable part."""
    if "merged_from" in volume.metadata:
        raise BakeError(f"{name} is already a merged volume; merge only the parts of one bake")
    if not is_part(volume):
        raise BakeError(f"{name} is a finished volume, not a part; merge only the parts of one bake")
    if not volume.metadata.get("scene_hash"):
        raise BakeError(f"{name} has no scene hash, so it cannot be matched to a bake")
    part, probes = _part_entry(volume.metadata), _probes_entry(volume.metadata)
    if not isinstance(part, dict) or not isinstance(probes, dict):
        raise BakeError(f"{name} has unreadable part metadata")
    if probes.get("partition") != PARTITION:
        raise BakeError(f"{name} was split by partition {probes.get('partition')!r}; this version merges {PARTITION!r}")
    try:
        index, count = _checked_part(part.get("index"), part.get("count"))
        size = _positive_int("probes_per_render", probes.get("probes_per_render"))
    except (TypeError, ValueError) as error:
        raise BakeError(f"{name} has unreadable part metadata: {error}") from None
    return index, count, size


def _bake_difference(volume, reference):
    """The first thing that shows two parts come from different bakes, as text; None when they agree."""
    def identity(v):
        return {
            "scene hash": v.metadata.get("scene_hash"),
            "Blender version": v.metadata.get("blender_version"),
            "grid resolution": tuple(v.resolution),
            "SH order": v.lmax,
            "part count": _part_entry(v.metadata)["count"],
            "probes per render": v.metadata["probes"]["probes_per_render"],
            "gradients stored": v.gradients is not None,
            "visibility refinement": v.visibility_refinement,
        }

    ours, theirs = identity(volume), identity(reference)
    for label, value in ours.items():
        if value != theirs[label]:
            return f"{label} {value!r} differs from {theirs[label]!r}"
    for key in sorted((set(volume.settings) | set(reference.settings)) - {_PART_KEY, _LEGACY_PART_KEY}):
        if volume.settings.get(key) != reference.settings.get(key):
            return f"setting {key} {volume.settings.get(key)!r} differs from {reference.settings.get(key)!r}"
    if [lamp.to_dict() for lamp in volume.lamps] != [lamp.to_dict() for lamp in reference.lamps]:
        return "the lamps differ"
    # Matrices computed on different CPUs may differ in the last bits; a moved volume differs far more.
    if not np.allclose(volume.world_from_grid, reference.world_from_grid, rtol=1e-9, atol=1e-12):
        return "the volume transforms differ"
    return None


def merge(parts, names=None):
    """Merge the parts of one split bake into the finished ProbeVolume.

    parts: list of ProbeVolume parts (any order); names: their file names, for messages (defaults to
    "part 1", "part 2", ...). Refuses with BakeError, naming the files and parts, when a volume is not
    a part or is already merged, when the parts come from different bakes (scene hash, Blender version,
    grid, world_from_grid, SH order, visibility refinement, part count, settings other than the part,
    lamps), or when a part is missing or given twice. Each part contributes only the probes of its own
    part, lamp visibility included (each probe's block of nodes). The merged volume, at the parts'
    visibility refinement, then gets ``apply_neighbour_steps``; its settings have part (0, 1) and its
    metadata ``merged_from`` instead of ``part`` and ``probes``. The result depends only on the set of
    parts: merging the same parts again, in any order, gives the same volume.
    """
    parts = list(parts)
    names = [f"part {n + 1}" for n in range(len(parts))] if names is None else [str(name) for name in names]
    if len(names) != len(parts):
        raise ValueError(f"names must name every part: {len(names)} names for {len(parts)} parts")
    if not parts:
        raise BakeError("no parts to merge")

    part_of = [_part_of(part, name) for part, name in zip(parts, names)]
    for part, name in zip(parts[1:], names[1:]):
        difference = _bake_difference(part, parts[0])
        if difference:
            raise BakeError(f"{name} is not from the same bake as {names[0]}: {difference}")
    for part, name, (index, count, size) in zip(parts, names, part_of):
        expected = part_metadata(part.resolution, size, index, count)["probes"]
        if _probes_entry(part.metadata) != expected:
            raise BakeError(f"{name} describes its probes as {_probes_entry(part.metadata)}, "
                            f"but part {index}/{count} of this grid is {expected}")

    count = part_of[0][1]
    by_index = {}
    for (index, _, _), name in zip(part_of, names):
        if index in by_index:
            raise BakeError(f"part {index}/{count} is given twice: {by_index[index]} and {name}")
        by_index[index] = name
    missing = [index for index in range(count) if index not in by_index]
    if missing:
        listed = ", ".join(f"{index}/{count}" for index in missing)
        raise BakeError(f"missing part{'s' if len(missing) > 1 else ''} {listed}: {len(parts)} of {count} parts given")

    ordered = sorted(zip(part_of, parts), key=lambda item: item[0][0])
    first = ordered[0][1]
    covered = [part_probes(part.resolution, size, index, count) for (index, count, size), part in ordered]
    fields = {}
    for field in _PROBE_FIELDS:
        if getattr(first, field) is None:
            fields[field] = None
            continue
        rows = np.zeros_like(_probe_rows(first, field))
        for probes, (_, part) in zip(covered, ordered):
            rows[probes] = _probe_rows(part, field)[probes]
        fields[field] = _from_probe_rows(first, field, rows)

    settings = {key: value for key, value in first.settings.items() if key != _LEGACY_PART_KEY}
    settings[_PART_KEY] = [0, 1]
    metadata = {key: value for key, value in first.metadata.items() if key not in _PART_KEYS}
    metadata["merged_from"] = {"part_count": count, "partition": PARTITION, "probes_per_render": part_of[0][2]}
    merged = first.replace(settings=settings, metadata=metadata, **fields)
    return apply_neighbour_steps(merged)

