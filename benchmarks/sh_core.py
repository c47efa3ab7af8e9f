"""Throughput of the SH core: sh.evaluate and sh.project_equirect (512 x 256 RGB) at lmax 2, 4, 8.

Run: .venv/bin/python benchmarks/sh_core.py
Every number is a median of several repetitions measured in this run. Two questions answered:
- bandwidth: bytes of the (pixels x K) float64 basis matrix written and read back per second,
  against numpy's memory-copy bandwidth (read + write) measured here;
- Python overhead: a tiny image costs only the per-call Python work (a few numpy calls per
  coefficient); the big image pays it once per chunk. If chunks x tiny is a small share of the
  big image's time, the Python loop is not the bound.
"""

import os
import statistics
import sys
import time

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
from sh_probes_addon import sh  # noqa: E402
from sh_probes_addon.sh import projection  # noqa: E402

WIDTH, HEIGHT, CHANNELS = 512, 256, 3
BANDS = (2, 4, 8)


def median_seconds(function, repeats):
    function()  # warm-up
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        function()
        times.append(time.perf_counter() - start)
    return statistics.median(times)


def copy_bandwidth(megabytes=64):
    source = np.random.default_rng(0).random(megabytes * 2**20 // 8)
    target = np.empty_like(source)
    seconds = median_seconds(lambda: np.copyto(target, source), 9)
    return 2 * source.nbytes / seconds  # read + write


def main():
    rng = np.random.default_rng(1)
    pixels = WIDTH * HEIGHT
    directions = rng.normal(size=(pixels, 3))
    image = rng.random((HEIGHT, WIDTH, CHANNELS))
    tiny = rng.random((4, 8, CHANNELS))
    bandwidth = copy_bandwidth()
    print(f"numpy memory copy: {bandwidth / 1e9:.2f} GB/s (read + write, 64 MB, median of 9)")
    print(f"{pixels} directions / pixels ({WIDTH} x {HEIGHT} x {CHANNELS} equirect), medians of 7")
    print("lmax   K  evaluate Mdir/s  project ms  Mpix/s  ns/(pix*K)  basis GB/s  of copy  product ms  Python share")
    for lmax in BANDS:
        count = sh.coeff_count(lmax)
        chunk = projection.samples_per_block(lmax)
        chunks = -(-pixels // chunk)
        evaluate_s = median_seconds(lambda: sh.evaluate(directions, lmax), 7)
        project_s = median_seconds(lambda: sh.project_equirect(image, lmax), 7)
        tiny_s = median_seconds(lambda: sh.project_equirect(tiny, lmax), 21)
        basis = sh.evaluate(directions[:chunk], lmax)
        product_s = chunks * median_seconds(lambda: basis.T @ image.reshape(-1, CHANNELS)[:chunk], 21)
        basis_rate = 2 * pixels * count * 8 / project_s  # written by evaluate, read by the product
        print(
            f"{lmax:4d} {count:3d} {pixels / evaluate_s / 1e6:15.2f} {project_s * 1e3:11.1f}"
            f" {pixels / project_s / 1e6:7.2f}"
            f" {project_s / (pixels * count) * 1e9:11.2f} {basis_rate / 1e9:11.2f} {basis_rate / bandwidth:8.1%}"
            f" {product_s * 1e3:11.2f} {chunks * tiny_s / project_s:13.1%}"
        )
    print(
        "Python share = chunks x (time of a 4 x 8 image) / full time; product ms = the matrix products alone.\n"
        "ns/(pix*K) roughly constant across lmax means the cost scales with pixels x coefficients, not calls.\n"
        "basis GB/s far below the copy bandwidth: moving the basis matrix is not the bound; the time goes to the\n"
        "recurrence's vector passes (about ten per coefficient), written coefficient-major so each store is contiguous."
    )


if __name__ == "__main__":
    main()
