"""``project-world (SCENE.blend | --image ENV | --cubemap DIR) --out VOL.exr [--order L]``: distant light into a
one-probe volume, projected with exact texel solid angles and no render (docs/quality.md)."""

from ..errors import SHProbesError
from ..settings import BakeSettings

# bpy and blender/ are imported inside run: --help runs without bpy.

HELP = ("project a world environment (a .blend's world, an equirect image or a cube-map folder) straight into SH, "
        "without rendering, as a one-probe volume")


def add_arguments(parser):
    source = parser.add_mutually_exclusive_group(required=True)
    source.add_argument("blend", nargs="?", metavar="SCENE.blend",
                        help="a .blend file whose scene world is projected (Background colour and strength, "
                             "Environment Texture, Mapping nodes)")
    source.add_argument("--image", metavar="ENV",
                        help="an equirectangular panorama (EXR, HDR or any format Blender reads), linear radiance, "
                             "+X at the image centre, +Y a quarter width from the left, +Z along the top")
    source.add_argument("--cubemap", metavar="DIR",
                        help="a folder of six faces named px nx py ny pz nz (or posx negx ...), any image extension; "
                             "each face is what a 90-degree camera at the centre sees along its axis, Z up on the "
                             "side faces (docs/quality.md)")
    parser.add_argument("--scene", help="scene of the .blend to use (default: the file's active scene)")
    parser.add_argument("--out", required=True, metavar="VOL.exr", help="output one-probe volume (written atomically)")
    parser.add_argument("--order", type=int, default=BakeSettings().lmax, metavar="L",
                        help="highest SH band, 0 to 32")


def run(args):
    import bpy

    from ..blender.world import world_volume

    if not 0 <= args.order <= 32:
        raise SHProbesError(f"--order must be between 0 and 32, got {args.order}")
    if args.blend:
        try:
            bpy.ops.wm.open_mainfile(filepath=args.blend, load_ui=False)
        except RuntimeError as error:
            raise SHProbesError(f"{args.blend}: cannot open ({str(error).strip()})") from None
        scene = bpy.data.scenes.get(args.scene) if args.scene else bpy.context.scene
        if scene is None:
            raise SHProbesError(f"{args.blend}: no scene named {args.scene!r}")
        volume = world_volume("WORLD", args.order, world=scene.world)
    elif args.image:
        volume = world_volume("IMAGE", args.order, path=args.image)
    else:
        volume = world_volume("CUBEMAP", args.order, path=args.cubemap)
    volume.save(args.out)
    source = volume.metadata.get("light") or args.image or args.cubemap
    print(f"sh_probes: projected {source} at order {args.order} into {args.out}")
    return 0
