"""``merge PART... --out VOL.exr``: join the parts of a split bake (bpy-free; docs/farm.md)."""

import os

from ..errors import BakeError
from ..partition import merge
from ..validity import DILATED, INVALID
from ..volume import ProbeVolume

HELP = "merge the parts of a split bake (bake --part I/N) into one volume"


def add_arguments(parser):
    parser.add_argument("parts", nargs="+", metavar="PART", help="part files written by bake --part I/N, in any order")
    parser.add_argument("--out", required=True, metavar="VOL.exr", help="merged volume (written atomically)")


def run(args):
    out = os.path.abspath(args.out)
    if any(os.path.abspath(part) == out for part in args.parts):
        raise BakeError(f"--out {args.out} is one of the parts; write the merged volume elsewhere")
    volume = merge([ProbeVolume.load(part) for part in args.parts], names=args.parts)
    volume.save(args.out)
    count = volume.metadata["merged_from"]["part_count"]
    dilated = int((volume.probe_state == DILATED).sum())
    invalid = int((volume.probe_state == INVALID).sum())
    print(f"sh_probes: merged {count} parts ({volume.probe_state.size} probes, {dilated} dilated, "
          f"{invalid} invalid) into {args.out}")
    return 0
