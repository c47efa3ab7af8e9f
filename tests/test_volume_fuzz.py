"""Fuzzing the probe-file reader: mutated valid files either load cleanly or raise ProbeFileError.

Valid files of format versions 1, 2 (a refined visibility grid) and 3 (relocated probes). Mutations: bit
flips, truncations, header edits (attribute values, sizes, names, JSON text, channel names), inserted and deleted bytes,
appended junk, spliced files and NaN or Inf written over a stored value. Nothing may reach OpenEXR in a
state it complains about: the C++ library must print nothing. Every kind of mutation must produce
refusals, and a NaN or Inf anywhere in the pixel data always is one.
"""

import math
import re
import struct

import numpy as np
import pytest

from sh_probes_addon import volume_file
from sh_probes_addon.errors import ProbeFileError
from sh_probes_addon.volume import ProbeVolume, local_from_grid

CASES = 1500


class StrictFakeLamp:
    """Stands in for lamps.Lamp; from_dict validates like a real one would."""

    kind = "SUN"

    def __init__(self, name, power):
        self.name, self.power = name, power

    def direct_irradiance(self, points, normals):
        return np.full((len(points), 3), self.power)

    def to_dict(self):
        return {"kind": self.kind, "name": self.name, "power": self.power}

    @classmethod
    def from_dict(cls, data):
        if data.get("kind") != "SUN" or not isinstance(data.get("name"), str):
            raise ValueError("not a sun")
        if not isinstance(data.get("power"), (int, float)):
            raise TypeError("power must be a number")
        return cls(data["name"], float(data["power"]))


@pytest.fixture
def fake_lamps_module(monkeypatch):
    monkeypatch.setattr(volume_file, "Lamp", StrictFakeLamp)  # the lamp model the reader builds lamps with


def valid_files():
    rng = np.random.default_rng(2024)

    def make(resolution, lmax, gradients, lamps, refinement=(1, 1, 1), relocated=False):
        count = (lmax + 1) ** 2
        fine = tuple(n * k for n, k in zip(resolution, refinement))
        relocation = np.zeros(resolution + (3,))
        if relocated:
            relocation[0, 0, 0] = rng.normal(size=3)
        return ProbeVolume(
            resolution,
            local_from_grid(resolution, 1.5),
            lmax,
            rng.normal(size=resolution + (count, 3)),
            rng.normal(size=resolution + (3, count, 3)) if gradients else None,
            backface_fraction=rng.uniform(size=resolution),
            probe_state=rng.integers(0, 4, size=resolution),
            noise=rng.uniform(size=resolution),
            lamps=[StrictFakeLamp(f"sun {n}", 2.0 + n) for n in range(lamps)],
            lamp_visibility=rng.uniform(size=(lamps,) + fine),
            settings={"lmax": lmax, "samples": 8, "seed": 3},
            metadata={"scene": "fuzz", "chunk": [0, 1]},
            visibility_refinement=refinement,
            relocation=relocation,
        ).to_bytes()

    return [make((3, 2, 4), 1, True, 1), make((1, 1, 1), 0, False, 0), make((8, 8, 1), 2, True, 2),
            make((3, 2, 2), 1, True, 1, (2, 1, 3)), make((2, 1, 1), 0, False, 2, (2, 2, 2)),
            make((2, 3, 2), 1, False, 1, relocated=True)]


def attribute_spans(data):
    """{name: (offset of the size field, value start, value end)} of a valid file's header."""
    spans, position = {}, 8
    while data[position] != 0:
        name_end = data.index(b"\0", position)
        type_end = data.index(b"\0", name_end + 1)
        size = struct.unpack_from("<i", data, type_end + 1)[0]
        start = type_end + 5
        spans[data[position:name_end].decode()] = (type_end + 1, start, start + size)
        position = start + size
    return spans, position + 1


INTERESTING_INTS = [0, 1, -1, 2, 3, 255, 256, 2**31 - 1, -(2**31), 65536, 65537, 1 << 24]
KINDS = 11
NON_FINITE_KIND = 10


def stored_value_offsets(data, header_end):
    """Byte offsets of every float32 pixel value of a valid file (after each scanline's 8-byte leader)."""
    first = struct.unpack_from("<Q", data, header_end)[0]
    rows = (first - header_end) // 8
    offsets = struct.unpack_from(f"<{rows}Q", data, header_end)
    row_bytes = struct.unpack_from("<i", data, offsets[0] + 4)[0]
    return [offset + 8 + 4 * k for offset in offsets for k in range(row_bytes // 4)]


def mutate(data, others, rng):
    """(mutated bytes, kind of mutation)."""
    data = bytearray(data)
    spans, header_end = attribute_spans(bytes(data))
    kind = int(rng.integers(0, KINDS))
    if kind == 0:  # bit flips anywhere
        for _ in range(rng.integers(1, 9)):
            data[rng.integers(len(data))] ^= 1 << rng.integers(8)
    elif kind == 1:  # bit flips in the header
        for _ in range(rng.integers(1, 4)):
            data[rng.integers(header_end)] ^= 1 << rng.integers(8)
    elif kind == 2:  # truncation
        del data[rng.integers(len(data)):]
    elif kind == 3:  # an attribute value overwritten with random bytes
        _, start, end = spans[rng.choice(sorted(spans))]
        for _ in range(rng.integers(1, 4)):
            if end > start:
                data[rng.integers(start, end)] = rng.integers(256)
    elif kind == 4:  # a 4-byte integer in the header (int attribute or size field) set to an edge value
        names = sorted(spans)
        size_field, start, end = spans[names[rng.integers(len(names))]]
        where = size_field if rng.integers(2) or end - start < 4 else start + 4 * rng.integers((end - start) // 4)
        data[where:where + 4] = struct.pack("<i", INTERESTING_INTS[rng.integers(len(INTERESTING_INTS))])
    elif kind == 5:  # JSON text edited: a character replaced, or the value made syntactically odd
        name = rng.choice(["shProbesLamps", "shProbesSettings", "shProbesMetadata"])
        _, start, end = spans[name]
        if end > start:
            data[rng.integers(start, end)] = rng.choice(list(b'{}[]":,0123456789.eE-+ aN\\\x00\xff'))
    elif kind == 6:  # inserted or deleted bytes
        where = rng.integers(len(data))
        if rng.integers(2):
            data[where:where] = rng.bytes(int(rng.integers(1, 16)))
        else:
            del data[where:where + int(rng.integers(1, 16))]
    elif kind == 7:  # appended junk
        data += rng.bytes(int(rng.integers(1, 64)))
    elif kind == 8:  # a channel name edited
        _, start, end = spans["channels"]
        names = [m.start() for m in re.finditer(rb"[a-z]", bytes(data[start:end]))]
        data[start + names[rng.integers(len(names))]] = rng.choice(list(b"abcxyz.0129RGB\x00\x7f"))
    elif kind == 9:  # the header of one file on the body of another
        other = others[rng.integers(len(others))]
        _, other_header_end = attribute_spans(other)
        cut = rng.integers(other_header_end, len(other) + 1)
        data = data[:header_end] + other[cut - (len(data) - header_end):] if cut > other_header_end else data
    else:  # a stored value (coefficient, gradient, fraction, state or visibility) made NaN or infinite
        offsets = stored_value_offsets(bytes(data), header_end)
        where = offsets[rng.integers(len(offsets))]
        data[where:where + 4] = struct.pack("<f", [math.nan, math.inf, -math.inf][rng.integers(3)])
    return bytes(data), kind


def test_mutated_files_load_cleanly_or_raise_probe_file_error(fake_lamps_module, capfd):
    files = valid_files()
    for data in files:
        assert ProbeVolume.from_bytes(data).to_bytes() == data
    rng = np.random.default_rng(99)
    outcomes = {"loaded": 0, "refused": 0}
    refused_by_kind = [0] * KINDS
    messages = set()
    for case in range(CASES):
        original = files[case % len(files)]
        data, kind = mutate(original, files, rng)
        try:
            loaded = ProbeVolume.from_bytes(data, f"case{case}.exr")
        except ProbeFileError as error:
            assert str(error).startswith(f"case{case}.exr: ")
            messages.add(re.sub(r"[0-9]+", "#", str(error).split(": ", 1)[1])[:40])
            outcomes["refused"] += 1
            refused_by_kind[kind] += 1
            continue
        assert kind != NON_FINITE_KIND, f"case {case}: a NaN or Inf value loaded"
        outcomes["loaded"] += 1
        # A clean load passes the constructor's validation again and round-trips bit for bit.
        again = ProbeVolume(loaded.resolution, loaded.world_from_grid, loaded.lmax, loaded.coefficients,
                            loaded.gradients, loaded.backface_fraction, loaded.probe_state, loaded.noise,
                            loaded.lamps, loaded.lamp_visibility, loaded.settings, loaded.metadata,
                            loaded.visibility_refinement, loaded.relocation)
        assert again == loaded
        assert ProbeVolume.from_bytes(loaded.to_bytes()) == loaded
        assert np.all(np.isfinite(loaded.coefficients))
    assert outcomes["loaded"] > 50 and outcomes["refused"] > 500, outcomes
    assert min(refused_by_kind) > 10, refused_by_kind
    assert len(messages) >= 15, messages
    printed = capfd.readouterr()
    assert printed.err == "" and printed.out == ""
    with capfd.disabled():  # docs/reliability.md quotes it (pytest -s)
        print(f"\nfuzz: {outcomes['refused']} refused ({len(messages)} distinct messages), {outcomes['loaded']} loaded")
