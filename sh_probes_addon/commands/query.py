"""``query``: irradiance of a baked probe volume at given points and normals (bpy-free)."""

import io

import numpy as np

from ..errors import SHProbesError
from ..volume import ProbeVolume, write_atomic

HELP = "Irradiance E of a baked volume at points and normals (.npy files); a white diffuse surface shows E / pi."


def add_arguments(parser):
    parser.add_argument("volume", help="probe volume file (.exr) written by the bake")
    parser.add_argument("--points", required=True, help=".npy array (N, 3) of world positions in metres")
    parser.add_argument("--normals", required=True, help=".npy array (N, 3) of surface normals (any length > 0)")
    parser.add_argument("--out", required=True,
                        help="output .npy file: irradiance (N, 3) float64 RGB, the integral of radiance x cosine "
                             "over the hemisphere (lamps evaluated on the fly included)")
    parser.add_argument("--no-gradients", action="store_true",
                        help="blend the probes' coefficients only, ignoring their spatial gradients")


def run(args):
    probe_volume = ProbeVolume.load(args.volume)
    points = _load_vectors(args.points)
    normals = _load_vectors(args.normals)
    if normals.shape != points.shape:
        raise SHProbesError(f"{args.normals}: normals have shape {normals.shape}, points {points.shape}")
    try:
        irradiance = probe_volume.irradiance(points, normals, use_gradients=not args.no_gradients)
    except ValueError as error:
        raise SHProbesError(f"cannot query {args.volume}: {error}") from None
    buffer = io.BytesIO()
    np.save(buffer, irradiance)
    write_atomic(args.out, buffer.getvalue())
    print(f"sh_probes: wrote the irradiance at {len(points)} points to {args.out}")
    return 0


def _load_vectors(path):
    """A finite (N, 3) float64 array from a .npy file (never unpickled); problems raise SHProbesError."""
    try:
        array = np.load(path, allow_pickle=False)
    except OSError as error:
        raise SHProbesError(f"{path}: cannot read: {error.strerror or error}") from None
    except ValueError as error:
        raise SHProbesError(f"{path}: not a .npy array file ({error})") from None
    if not isinstance(array, np.ndarray) or array.ndim != 2 or array.shape[1] != 3:
        raise SHProbesError(f"{path}: expected an array of shape (N, 3), got {getattr(array, 'shape', '?')}")
    if array.dtype.kind not in "fiu":
        raise SHProbesError(f"{path}: expected real numbers, got dtype {array.dtype}")
    array = array.astype(np.float64)
    if not np.all(np.isfinite(array)):
        raise SHProbesError(f"{path}: contains NaN or Inf values")
    return array
