"""``export-three VOL.exr --out DIR``: the volume as a three.js light-probe grid (bpy-free; docs/three.md)."""

from ..export_three import export_three
from ..volume import ProbeVolume

HELP = ("write DIR/probes.json and probes.bin for three.js's LightProbeGrid (clients/three/sh-probes-three.js): "
        "bands 0-2 in three.js's Y-up frame, on-the-fly lamps baked in")


def add_arguments(parser):
    parser.add_argument("volume", help="probe volume file (.exr) written by the bake")
    parser.add_argument("--out", required=True, metavar="DIR", help="directory for probes.json and probes.bin")
    parser.add_argument("--resolution", nargs=3, type=int, metavar=("NX", "NY", "NZ"),
                        help="resample onto NX x NY x NZ probes (Blender axes) over the volume's world bounding "
                             "box, using its gradients; needed for rotated or sheared volumes (default: the "
                             "volume's own probes, gradients dropped)")


def run(args):
    report = export_three(ProbeVolume.load(args.volume), args.out, args.resolution, name=args.volume)
    truncation, error = report["truncation_error"], report["irradiance_error_at_probes"]
    print(f"sh_probes: wrote {args.out}/probes.json ({'x'.join(map(str, report['source_resolution']))} probes "
          f"{'resampled' if report['resampled'] else 'as baked'}, {report['lamps_baked']} on-the-fly lamps baked "
          f"in, gradients {report['gradients']}, {report['bands_dropped']} bands dropped)")
    print(f"sh_probes: band truncation error (RMS over normals) median {truncation['median']:.3%}, "
          f"max {truncation['max']:.3%}; irradiance error at the probes against the volume median "
          f"{error['median']:.3%}, p90 {error['p90']:.3%}, max {error['max']:.3%}")
    return 0
