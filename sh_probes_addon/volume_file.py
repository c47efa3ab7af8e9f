"""The probe volume file, bpy-free: ``ProbeVolume`` to OpenEXR bytes and back (docs/file-format.md).

Reading checks every byte of the structure itself (magic, header attributes, channel list, scanline
offsets) before OpenEXR decodes anything, so a malformed file raises ProbeFileError naming it and
never reaches the C++ library. ``volume.ProbeVolume.to_bytes`` and ``from_bytes`` call this module.
"""

import io
import json
import math
import struct

import numpy as np
import OpenEXR

from . import sh, visibility_grid
from .errors import ProbeFileError
from .lamps import Lamp

__all__ = ["FORMAT_NAME", "FORMAT_VERSION", "MAX_CHANNELS", "MAX_FILE_BYTES", "to_bytes", "read_fields", "json_text",
           "lamp_dicts", "channel_count"]


FORMAT_NAME = "sh_probes.volume"
FORMAT_VERSION = 3  # 2: the refined visibility grid (shProbesVisibilityRefinement, a channel per block node);
# 3: version 2 plus each probe's relocation (probe.relocation.x, .y, .z)

# Caps on what a file may declare, checked against the header before anything large is allocated.
MAX_LMAX = 32
MAX_AXIS = 65536
MAX_PROBES = 1 << 24
MAX_LAMPS = 1024
# OpenEXR (3.5) cannot open a file of more channels, which a refined grid reaches: 1 lamp at refinement 8
# is 512 channels, 64 of them are too many. Writing refuses such a volume, reading such a header.
MAX_CHANNELS = 32767
MAX_HEADER_BYTES = 64 << 20
MAX_PAYLOAD_BYTES = 4 << 30
MAX_FILE_BYTES = MAX_HEADER_BYTES + MAX_PAYLOAD_BYTES

_COLORS = ("R", "G", "B")
_AXES = ("x", "y", "z")


def json_text(value):
    """Compact ASCII JSON without NaN or Inf, numpy values as plain numbers: how the header stores JSON."""
    return json.dumps(value, allow_nan=False, ensure_ascii=True, separators=(",", ":"), default=_numpy_to_python)


def _numpy_to_python(value):
    """Lets metadata hold numpy scalars and arrays (timings, counts), stored as plain JSON numbers and lists."""
    if isinstance(value, (np.generic, np.ndarray)):
        return value.tolist()
    raise TypeError(f"{type(value).__name__} is not JSON-serialisable")


def lamp_dicts(lamps):
    """``lamps`` as the JSON-ready dicts the header stores."""
    return [json.loads(json_text(lamp.to_dict())) for lamp in lamps]


# File layout ---------------------------------------------------------------------------------------


def _channel_layout(lmax, has_gradients, lamp_count, version=1, refinement=(1, 1, 1)):
    """[(channel name, field, index into the field's per-probe trailing axes)], the one source of names.
    Visibility is per probe (lamp, block entry); version 1 names the one entry ``lamp.{n}.visibility``,
    versions 2 and 3 name node (k i + a, k j + b, k l + c) of probe (i, j, l) ``lamp.{n}.visibility.{a}.{b}.{c}``.
    Version 3 adds the probes' relocation, ``probe.relocation.{x,y,z}``."""
    count = sh.coeff_count(lmax)
    layout = [(f"sh.{k}.{color}", "coefficients", (k, c)) for k in range(count) for c, color in enumerate(_COLORS)]
    if has_gradients:
        layout += [
            (f"dsh_d{axis}.{k}.{color}", "gradients", (a, k, c))
            for a, axis in enumerate(_AXES)
            for k in range(count)
            for c, color in enumerate(_COLORS)
        ]
    layout += [
        ("probe.backface", "backface_fraction", ()),
        ("probe.noise", "noise", ()),
        ("probe.state", "probe_state", ()),
    ]
    if version >= 3:
        layout += [(f"probe.relocation.{axis}", "relocation", (a,)) for a, axis in enumerate(_AXES)]
    if version == 1:
        layout += [(f"lamp.{n}.visibility", "lamp_visibility", (n, 0)) for n in range(lamp_count)]
    else:
        nodes = list(np.ndindex(*refinement))  # block order: entry (a ky + b) kz + c
        layout += [(f"lamp.{n}.visibility.{a}.{b}.{c}", "lamp_visibility", (n, entry))
                   for n in range(lamp_count) for entry, (a, b, c) in enumerate(nodes)]
    return layout


def channel_count(lmax, has_gradients, lamp_count, refinement, relocated=False):
    """Channels of the file of a volume of order ``lmax``, with gradients or not, ``lamp_count`` on-the-fly
    lamps at visibility ``refinement`` (three ints), with relocated probes or not: at most MAX_CHANNELS can
    be written."""
    return (sh.coeff_count(lmax) * 3 * (4 if has_gradients else 1) + 3 + lamp_count * math.prod(refinement)
            + (3 if relocated else 0))


_MAGIC = b"\x76\x2f\x31\x01"
_LONG_NAMES_FLAG = 0x400
_PIXEL_TYPE_FLOAT = 2
_FIXED_ATTRIBUTE_FORMATS = {
    "int": "<i", "float": "<f", "double": "<d", "v2i": "<2i", "v2f": "<2f", "v2d": "<2d", "v3i": "<3i",
    "v3f": "<3f", "v3d": "<3d", "m33f": "<9f", "m33d": "<9d", "m44f": "<16f", "m44d": "<16d", "box2i": "<4i",
    "box2f": "<4f", "compression": "<B", "lineOrder": "<B", "envmap": "<B", "rational": "<iI",
    "timecode": "<2I", "keycode": "<7i", "chromaticities": "<8f",
}
_STANDARD_ATTRIBUTE_TYPES = {
    "channels": "chlist", "compression": "compression", "dataWindow": "box2i", "displayWindow": "box2i",
    "lineOrder": "lineOrder", "pixelAspectRatio": "float", "screenWindowCenter": "v2f",
    "screenWindowWidth": "float", "type": "string",
}
_OUR_ATTRIBUTE_TYPES = {
    "shProbesFormat": "string", "shProbesVersion": "int", "shProbesResolution": "v3i", "shProbesLmax": "int",
    "shProbesWorldFromGrid": "m44d", "shProbesGradients": "int", "shProbesLampCount": "int",
    "shProbesLamps": "string", "shProbesSettings": "string", "shProbesMetadata": "string",
    "shProbesVisibilityRefinement": "v3i",
}
_VERSION_2_ATTRIBUTES = {"shProbesVisibilityRefinement"}  # required from version 2, refused in version 1
_KNOWN_ATTRIBUTE_TYPES = {**_STANDARD_ATTRIBUTE_TYPES, **_OUR_ATTRIBUTE_TYPES}
# Names OpenEXR reads as structure (tiling, multi-part, deep data): a scanline probe file never has them.
_FORBIDDEN_ATTRIBUTES = {"tiles", "chunkCount", "name", "version", "maxSamplesPerPixel", "view", "multiView"}


class _Failure(Exception):
    """Internal: a problem found while reading, turned into ProbeFileError with the file name."""


def read_fields(data, name):
    """The ``ProbeVolume`` constructor's arguments read from the bytes ``data`` of a volume file, every
    byte of the structure checked first; ProbeFileError naming ``name`` for anything wrong."""
    try:
        return _parse_volume(data)
    except _Failure as failure:
        raise ProbeFileError(f"{name}: {failure}") from None


def _parse_volume(data):
    attributes, header_end = _parse_header(data)
    version = _attribute(attributes, "shProbesVersion", required=False)
    if _attribute(attributes, "shProbesFormat", required=False) != FORMAT_NAME or version is None:
        raise _Failure("not a sh_probes volume file (no shProbesFormat/shProbesVersion header)")
    if version > FORMAT_VERSION or version < 1:
        raise _Failure(
            f"unsupported format version {version} (this add-on reads versions 1 to {FORMAT_VERSION}; "
            "a newer sh_probes wrote it)" if version > FORMAT_VERSION else f"invalid format version {version}"
        )
    for attribute in _KNOWN_ATTRIBUTE_TYPES.keys() - _VERSION_2_ATTRIBUTES:
        _attribute(attributes, attribute, required=attribute != "type")
    resolution, lmax, has_gradients, lamp_count = _declared_dimensions(attributes)
    refinement = _declared_refinement(attributes, version)
    nx, ny, nz = resolution
    width, height = nx, ny * nz
    _check_image_attributes(attributes, width, height)

    declared = [channel for channel, _ in attributes["channels"][1]]
    described = f"lmax {lmax}, gradients {bool(has_gradients)}, {lamp_count} lamps" + (
        f", visibility refinement {refinement}" if version > 1 else "")
    needed = channel_count(lmax, has_gradients, lamp_count, refinement, version >= 3)
    if needed > MAX_CHANNELS:
        raise _Failure(f"{described} need {needed} channels, more than OpenEXR's {MAX_CHANNELS}")
    layout = _channel_layout(lmax, has_gradients, lamp_count, version, refinement)
    expected = sorted(channel for channel, _, _ in layout)
    if declared != expected:
        missing = sorted(set(expected) - set(declared))
        extra = sorted(set(declared) - set(expected))
        if not missing and not extra:
            raise _Failure("channel list is not sorted or has duplicates")
        problems = ([f"missing channels {_few(missing)}"] if missing else []) + (
            [f"unexpected channels {_few(extra)}"] if extra else [])
        raise _Failure(" and ".join(problems) + f" for {described}")
    for channel, (pixel_type, x_sampling, y_sampling) in attributes["channels"][1]:
        if pixel_type != _PIXEL_TYPE_FLOAT or (x_sampling, y_sampling) != (1, 1):
            raise _Failure(f"channel {channel} must be unsampled 32-bit float")
    _check_scanlines(data, header_end, width, height, len(layout))

    lamp_dicts = _json_attribute(attributes, "shProbesLamps", list)
    if len(lamp_dicts) != lamp_count:
        raise _Failure(f"header declares {lamp_count} lamps but describes {len(lamp_dicts)}")
    settings = _json_attribute(attributes, "shProbesSettings", dict)
    metadata = _json_attribute(attributes, "shProbesMetadata", dict)
    lamps = _lamps_from_dicts(lamp_dicts)

    planes = _decode_pixels(data, width, height)
    count = sh.coeff_count(lmax)
    arrays = {
        "coefficients": np.empty(resolution + (count, 3), dtype=np.float32),
        "backface_fraction": np.empty(resolution, dtype=np.float32),
        "noise": np.empty(resolution, dtype=np.float32),
        "probe_state": np.empty(resolution, dtype=np.float32),
    }
    if has_gradients:
        arrays["gradients"] = np.empty(resolution + (3, count, 3), dtype=np.float32)
    if version >= 3:
        arrays["relocation"] = np.empty(resolution + (3,), dtype=np.float32)
    blocks = np.empty(resolution + (lamp_count, math.prod(refinement)), dtype=np.float32)
    per_probe = dict(arrays, lamp_visibility=blocks)
    for channel, field, index in layout:
        per_probe[field][(Ellipsis,) + index] = planes.pop(channel).reshape(nz, ny, nx).transpose(2, 1, 0)
    arrays["lamp_visibility"] = visibility_grid.fine_from_blocks(np.moveaxis(blocks, 3, 0), refinement)
    world_from_grid = np.asarray(attributes["shProbesWorldFromGrid"][1], dtype=np.float64).reshape(4, 4).T
    return dict(resolution=resolution, world_from_grid=world_from_grid, lmax=lmax, lamps=lamps, settings=settings,
                metadata=metadata, visibility_refinement=refinement, **arrays)


def _few(names):
    return ", ".join(names[:4]) + (f" and {len(names) - 4} more" if len(names) > 4 else "")


def _parse_header(data):
    """Attributes {name: (type, value)} and the offset just past the header; strict, bounded, no OpenEXR."""
    if len(data) < 8 and _MAGIC.startswith(data[:4]):
        raise _Failure("file is empty or truncated")
    if data[:4] != _MAGIC:
        raise _Failure("not an OpenEXR file (bad magic number)")
    version_field = struct.unpack_from("<I", data, 4)[0]
    if version_field & 0xFF != 2:
        raise _Failure(f"unsupported OpenEXR version {version_field & 0xFF}")
    if version_field & ~0xFF & ~_LONG_NAMES_FLAG:
        raise _Failure("tiled, deep or multi-part OpenEXR files are not probe volumes")
    name_limit = 255 if version_field & _LONG_NAMES_FLAG else 31
    limit = min(len(data), MAX_HEADER_BYTES)
    overrun = "header is truncated" if limit == len(data) else f"header exceeds the {MAX_HEADER_BYTES}-byte limit"
    position, attributes = 8, {}
    while True:
        if position >= limit:
            raise _Failure(overrun)
        if data[position] == 0:
            return attributes, position + 1
        attribute, position = _read_name(data, position, limit, name_limit, "attribute name")
        kind, position = _read_name(data, position, limit, name_limit, f"type of attribute {attribute}")
        if position + 4 > limit:
            raise _Failure(overrun)
        size = struct.unpack_from("<i", data, position)[0]
        position += 4
        if size < 0:
            raise _Failure(f"attribute {attribute} has a negative size")
        if position + size > limit:
            raise _Failure(overrun)
        raw = data[position:position + size]
        position += size
        if attribute in attributes:
            raise _Failure(f"attribute {attribute} appears twice")
        if attribute in _FORBIDDEN_ATTRIBUTES:
            raise _Failure(f"unexpected structural attribute {attribute}")
        attributes[attribute] = (kind, _decode_attribute(attribute, kind, raw, name_limit))


def _read_name(data, position, limit, name_limit, what):
    end = data.find(b"\0", position, min(limit, position + name_limit + 1))
    if end <= position:
        raise _Failure(f"{what} is empty, too long or truncated")
    try:
        return data[position:end].decode("ascii"), end + 1
    except UnicodeDecodeError:
        raise _Failure(f"{what} is not ASCII") from None


def _decode_attribute(attribute, kind, raw, name_limit):
    if kind in _FIXED_ATTRIBUTE_FORMATS:
        layout = _FIXED_ATTRIBUTE_FORMATS[kind]
        if len(raw) != struct.calcsize(layout):
            raise _Failure(f"attribute {attribute} of type {kind} has size {len(raw)}")
        values = struct.unpack(layout, raw)
        return values[0] if len(values) == 1 else values
    if kind == "string":
        try:
            return raw.decode("utf-8")
        except UnicodeDecodeError:
            raise _Failure(f"attribute {attribute} is not valid UTF-8") from None
    if kind == "chlist":
        return _decode_channel_list(raw, name_limit)
    raise _Failure(f"attribute {attribute} has unsupported type {kind}")


def _decode_channel_list(raw, name_limit):
    """[(name, (pixel type, x sampling, y sampling))] from a chlist attribute, which must end exactly."""
    channels, position = [], 0
    while True:
        if position >= len(raw):
            raise _Failure("channel list is truncated")
        if raw[position] == 0:
            if position + 1 != len(raw):
                raise _Failure("channel list has trailing bytes")
            return channels
        channel, position = _read_name(raw, position, len(raw), name_limit, "channel name")
        if position + 16 > len(raw):
            raise _Failure("channel list is truncated")
        pixel_type, _, x_sampling, y_sampling = struct.unpack_from("<iIii", raw, position)
        position += 16
        channels.append((channel, (pixel_type, x_sampling, y_sampling)))


def _attribute(attributes, attribute, required=True):
    """Value of a header attribute, checking its type; None when absent and not required."""
    expected = _KNOWN_ATTRIBUTE_TYPES[attribute]
    if attribute not in attributes:
        if required:
            raise _Failure(f"header attribute {attribute} is missing")
        return None
    kind, value = attributes[attribute]
    if kind != expected:
        raise _Failure(f"header attribute {attribute} has type {kind}, expected {expected}")
    return value


def _declared_dimensions(attributes):
    """Resolution, lmax, gradients flag and lamp count from the header, each checked against its cap."""
    resolution = tuple(_attribute(attributes, "shProbesResolution"))
    if any(not 1 <= n <= MAX_AXIS for n in resolution) or math.prod(resolution) > MAX_PROBES:
        raise _Failure(f"absurd resolution {resolution} (limits: 1 to {MAX_AXIS} per axis, {MAX_PROBES} probes)")
    lmax = _attribute(attributes, "shProbesLmax")
    if not 0 <= lmax <= MAX_LMAX:
        raise _Failure(f"SH order {lmax} outside 0 to {MAX_LMAX}")
    has_gradients = _attribute(attributes, "shProbesGradients")
    if has_gradients not in (0, 1):
        raise _Failure(f"shProbesGradients must be 0 or 1, got {has_gradients}")
    lamp_count = _attribute(attributes, "shProbesLampCount")
    if not 0 <= lamp_count <= MAX_LAMPS:
        raise _Failure(f"lamp count {lamp_count} outside 0 to {MAX_LAMPS}")
    return resolution, lmax, has_gradients, lamp_count


def _declared_refinement(attributes, version):
    """The visibility refinement: (1, 1, 1) in version 1, which must not declare one; required from version 2."""
    if version == 1:
        if "shProbesVisibilityRefinement" in attributes:
            raise _Failure("header attribute shProbesVisibilityRefinement is not part of format version 1")
        return (1, 1, 1)
    refinement = tuple(_attribute(attributes, "shProbesVisibilityRefinement"))
    if any(not 1 <= k <= visibility_grid.MAX_REFINEMENT for k in refinement):
        raise _Failure(f"visibility refinement {refinement} outside 1 to {visibility_grid.MAX_REFINEMENT} per axis")
    return refinement


def _check_image_attributes(attributes, width, height):
    """The standard attributes hold what this format writes, so OpenEXR never sees a header it rejects."""
    window = (0, 0, width - 1, height - 1)
    if _attribute(attributes, "dataWindow") != window:
        raise _Failure(f"data window {_attribute(attributes, 'dataWindow')} disagrees with the resolution "
                       f"(expected {window})")
    if _attribute(attributes, "displayWindow") != window:
        raise _Failure("display window differs from the data window")
    if _attribute(attributes, "compression") != 0:
        raise _Failure("compressed files are not supported (sh_probes writes uncompressed scanlines)")
    if _attribute(attributes, "lineOrder") != 0:
        raise _Failure("line order must be increasing y")
    aspect = _attribute(attributes, "pixelAspectRatio")
    if not (math.isfinite(aspect) and 1e-6 <= aspect <= 1e6):
        raise _Failure(f"invalid pixel aspect ratio {aspect}")
    screen_width = _attribute(attributes, "screenWindowWidth")
    if not (math.isfinite(screen_width) and screen_width >= 0.0):
        raise _Failure(f"invalid screen window width {screen_width}")
    if not all(math.isfinite(value) for value in _attribute(attributes, "screenWindowCenter")):
        raise _Failure("invalid screen window centre")
    storage = _attribute(attributes, "type", required=False)
    if storage not in (None, "scanlineimage"):
        raise _Failure(f"image type {storage!r} is not a scanline image")


def _check_scanlines(data, header_end, width, height, channel_count):
    """Offset table and every scanline's leader must be exactly those of an uncompressed image."""
    row_bytes = width * channel_count * 4
    payload = height * (8 + 8 + row_bytes)
    if payload > MAX_PAYLOAD_BYTES:
        raise _Failure(f"pixel data of {payload} bytes exceeds the {MAX_PAYLOAD_BYTES}-byte limit")
    expected_size = header_end + payload
    if len(data) < expected_size:
        raise _Failure(f"file is truncated ({len(data)} bytes, the header implies {expected_size})")
    if len(data) > expected_size:
        raise _Failure(f"file has {len(data) - expected_size} unexpected bytes after the pixel data")
    table_end = header_end + 8 * height
    offsets = np.frombuffer(data, dtype="<u8", count=height, offset=header_end)
    expected = table_end + np.arange(height, dtype=np.uint64) * np.uint64(8 + row_bytes)
    if not np.array_equal(offsets, expected):
        raise _Failure("scanline offset table is corrupt")
    leaders = np.ndarray((height, 2), dtype="<i4", buffer=data, offset=table_end, strides=(8 + row_bytes, 4))
    if not (np.array_equal(leaders[:, 0], np.arange(height)) and np.all(leaders[:, 1] == row_bytes)):
        raise _Failure("scanline headers are corrupt")


def _decode_pixels(data, width, height):
    """{channel: (height, width) float32} decoded by OpenEXR from bytes whose structure is already checked."""
    try:
        image = OpenEXR.File(io.BytesIO(data), separate_channels=True)
        planes = {channel: value.pixels for channel, value in image.channels().items()}
    except Exception as error:  # the library's own errors; the structure was checked, so this is unexpected
        raise _Failure(f"OpenEXR could not decode the pixels: {error}") from None
    for channel, pixels in planes.items():
        if pixels.dtype != np.float32 or pixels.shape != (height, width):
            raise _Failure(f"channel {channel} decoded with shape {pixels.shape} and type {pixels.dtype}")
    return planes


def _json_attribute(attributes, attribute, kind):
    def refuse_constant(constant):
        raise ValueError(f"{constant} is not allowed")

    try:
        value = json.loads(_attribute(attributes, attribute), parse_constant=refuse_constant)
    except (ValueError, RecursionError) as error:
        raise _Failure(f"header attribute {attribute} is not valid JSON: {error}") from None
    if not isinstance(value, kind):
        raise _Failure(f"header attribute {attribute} must hold a JSON {'object' if kind is dict else 'array'}")
    return value


def _lamps_from_dicts(lamp_dicts):
    if not lamp_dicts:
        return []
    lamps = []
    for number, description in enumerate(lamp_dicts):
        if not isinstance(description, dict):
            raise _Failure(f"lamp {number} is not a JSON object")
        try:
            lamps.append(Lamp.from_dict(description))
        except (KeyError, TypeError, ValueError, AttributeError) as error:
            raise _Failure(f"lamp {number} is invalid: {error}") from None
    return lamps


def to_bytes(volume):
    """``volume`` (a ProbeVolume) as an OpenEXR file (docs/file-format.md), bytes: format version 3 with
    relocated probes, else version 1 at visibility refinement 1 (what earlier versions wrote), else 2."""
    nx, ny, nz = volume.resolution
    # The lowest version that holds the volume: byte for byte what the writers of that version wrote.
    version = 3 if volume.relocated else 1 if volume.visibility_refinement == (1, 1, 1) else 2
    header = {
        "compression": OpenEXR.NO_COMPRESSION,
        "type": OpenEXR.scanlineimage,
        "shProbesFormat": FORMAT_NAME,
        "shProbesVersion": version,
        "shProbesResolution": np.array(volume.resolution, dtype=np.int32),
        "shProbesLmax": volume.lmax,
        # Imath's M44d multiplies row vectors: store the transpose so Imath readers get p * M.
        "shProbesWorldFromGrid": np.ascontiguousarray(volume.world_from_grid.T),
        "shProbesGradients": int(volume.gradients is not None),
        "shProbesLampCount": len(volume.lamps),
        "shProbesLamps": json_text(lamp_dicts(volume.lamps)),
        "shProbesSettings": json_text(volume.settings),
        "shProbesMetadata": json_text(volume.metadata),
    }
    if version > 1:
        header["shProbesVisibilityRefinement"] = np.array(volume.visibility_refinement, dtype=np.int32)
    needed = channel_count(volume.lmax, volume.gradients is not None, len(volume.lamps), volume.visibility_refinement,
                           volume.relocated)
    if needed > MAX_CHANNELS:
        raise ProbeFileError(f"the volume needs {needed} channels, more than the {MAX_CHANNELS} an OpenEXR "
                             "file can hold: store fewer on-the-fly lamps or a lower visibility refinement")
    per_probe = _per_probe_fields(volume)
    layout = _channel_layout(volume.lmax, volume.gradients is not None, len(volume.lamps), version,
                             volume.visibility_refinement)
    channels = {
        name: np.ascontiguousarray(
            per_probe[field][(Ellipsis,) + index].astype(np.float32).transpose(2, 1, 0).reshape(nz * ny, nx)
        )
        for name, field, index in layout
    }
    stream = io.BytesIO()
    OpenEXR.File(header, channels).write(stream)
    return stream.getvalue()


def _per_probe_fields(volume):
    """The stored arrays with the probe axes first, keyed by field name; lamp_visibility as
    (nx, ny, nz, lamps, block entry)."""
    blocks = visibility_grid.blocks_from_fine(volume.lamp_visibility, volume.visibility_refinement)
    fields = {
        "coefficients": volume.coefficients,
        "backface_fraction": volume.backface_fraction,
        "noise": volume.noise,
        "probe_state": volume.probe_state,
        "relocation": volume.relocation,
        "lamp_visibility": np.moveaxis(blocks, 0, 3),
    }
    if volume.gradients is not None:
        fields["gradients"] = volume.gradients
    return fields
