"""Shared helpers for the benchmarks: the repository on sys.path, a fresh scene, timing medians, the
sampling spread of error statistics and markdown tables. Import it first (``import common`` from a
benchmark script; it adds the repository root to sys.path so ``sh_probes_addon`` and
``benchmarks.scenes`` import).
"""

import os
import statistics
import sys
import time

import numpy as np

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
if ROOT not in sys.path:
    sys.path.insert(0, ROOT)


def fresh_scene():
    """bpy's empty factory scene (the add-on is not registered); returns the scene."""
    import bpy  # here: tradeoff.py imports this module in bpy-free tests

    bpy.ops.wm.read_factory_settings(use_empty=True)
    return bpy.context.scene


class Timing:
    """Wall and CPU seconds of repeated runs: ``wall`` and ``cpu`` are their medians. CPU time counts
    every thread of this process (Cycles renders in-process), so it is the steadier figure on a
    machine shared with other work."""

    def __init__(self):
        self.walls, self.cpus = [], []

    def run(self, function, *args, **kwargs):
        """Call ``function`` once, record its times; returns its result."""
        wall, cpu = time.perf_counter(), time.process_time()
        result = function(*args, **kwargs)
        self.walls.append(time.perf_counter() - wall)
        self.cpus.append(time.process_time() - cpu)
        return result

    @property
    def wall(self):
        return statistics.median(self.walls)

    @property
    def cpu(self):
        return statistics.median(self.cpus)


def sampling_spread(errors, draws=4000):
    """How far the sampling of the points moves the median and the p90 of per-point ``errors``: the 5-95%
    range of each over ``draws`` bootstrap resamples of the points (a fixed seed), as 'low-high' table cells
    in percent."""
    errors = np.asarray(errors, dtype=np.float64)
    resampled = errors[np.random.default_rng(0).integers(0, len(errors), size=(int(draws), len(errors)))]
    cells = []
    for statistic in (np.median(resampled, axis=1), np.percentile(resampled, 90, axis=1)):
        low, high = np.percentile(statistic, [5, 95])
        cells.append(f"{100 * low:.2f}-{100 * high:.2f}")
    return tuple(cells)


def markdown_table(headers, rows):
    """A GitHub markdown table of ``rows`` (sequences of cells, formatted with str) under ``headers``."""
    lines = ["| " + " | ".join(headers) + " |", "|" + "|".join("---" for _ in headers) + "|"]
    lines += ["| " + " | ".join(str(cell) for cell in row) + " |" for row in rows]
    return "\n".join(lines)


def verdict(ok):
    return "yes" if ok else "**no**"
