"""The speed / accuracy trade, measured: bake the three benchmark scenes (benchmarks/scenes/) over one
knob at a time around each scene's default settings, and score every bake against Cycles plane truth.

Run:   .venv/bin/python benchmarks/tradeoff.py [--quick] [--no-eevee] [--out out]
Needs: matplotlib for the plot (.venv/bin/pip install -r requirements-bench.txt).

Knobs (one at a time; the default setting is shared by every knob): samples per probe, capture
resolution, SH order (1, 2, 3, 4, 6, 8), gradient mode, windowing and grid spacing (the default grid
scaled by 1/2, 1 and 2 along each axis; 1.5 in --quick). ``--quick`` sweeps fewer values, 64 points
instead of 256, 512 truth samples instead of 2048, and EEVEE with 128 bake samples instead of 2048.

For each bake: wall and CPU time of ``bake_volume`` (after one untimed warm-up bake per scene; CPU
time, ``TIME``, is what the plot, the Pareto front and the presets use); the relative irradiance error
at held-out random points with random normals against ``truth.plane_truth`` (per point
||E - E_truth|| / ||E_truth|| over RGB, the denominator floored at FLOOR_SHARE of the median ||E_truth||
so dark points do not divide by zero): median, p90 and max; and the most negative irradiance
``ProbeVolume.irradiance`` gives at those points and at every probe, for NORMALS_PER_POINT random
normals each (absolute, and over the median truth).

Outputs: out/tradeoff.csv (one row per scene and setting), out/tradeoff.png (median error against bake
CPU time per scene, Pareto front marked, default circled, presets starred) and, printed, a markdown table
of the presets Draft, Medium and High derived from the sweep (``PRESET_RULES``) and then baked and
measured on every scene, plus the EEVEE comparison (benchmarks/eevee_compare.py) unless --no-eevee.

``--auto TOL`` (with --quick: about 3 minutes of wall time on 2 cores) runs instead, per scene: Auto
at tolerance TOL and the sweep's settings (then EXTRA_CANDIDATES, cheapest first, until one meets it), all
scored in Auto's own measure at the probes; Auto and the cheapest setting that meets TOL are baked twice
more for a median CPU time; it prints the ratio and writes out/auto.csv (docs/quality.md, "Auto against
hand-picked settings").
"""

import argparse
import contextlib
import csv
import dataclasses
import os
import sys
import time

import numpy as np

import common  # first: puts the repository on sys.path
from sh_probes_addon.capture import LUMINANCE
from sh_probes_addon.surface_error import removed_in_quadrature
from sh_probes_addon.validity import INVALID

# What needs bpy (benchmarks.scenes, blender/, eevee_compare) is imported where it is used: the tests
# import this module's pure helpers without bpy.

FLOOR_SHARE = 0.05  # relative errors divide by at least this share of the median truth magnitude
NORMALS_PER_POINT = 32  # random normals per point in the search for negative irradiance

# Values swept per knob; the scene's default value is always added. Grid values are factors on the
# default resolution.
FULL_SWEEP = {
    "samples": (8, 16, 64, 128, 256),
    "capture_resolution": (6, 8, 16, 24),
    "lmax": (1, 2, 3, 4, 6, 8),
    "gradient_mode": ("NONE", "ANALYTIC", "FINITE_DIFFERENCE"),
    "window": ("NONE", "HANNING", "LANCZOS", "MIN_RINGING"),
    "grid": (0.5, 1.0, 2.0),
}
QUICK_SWEEP = {  # MIN_RINGING is left out: its per-probe strength search costs more than the rest together
    "samples": (8, 96),
    "capture_resolution": (6, 16),
    "lmax": (1, 2, 3, 4, 6, 8),
    "gradient_mode": ("NONE", "ANALYTIC", "FINITE_DIFFERENCE"),
    "window": ("NONE", "HANNING", "LANCZOS"),
    "grid": (0.5, 1.0, 1.5),
}

# Presets from the sweep, knob by knob, with t and e the geometric means over scenes of a value's bake
# time and median error relative to the default: Draft takes the fastest value with e <= 1.5, Medium
# the fastest with e <= 1.05, High the most accurate with t <= 3. Times within EQUAL_TIME of the fastest
# count as equal (the machine's load makes them jitter), and then the more accurate wins; errors
# within EQUAL_ERROR of the best count as equal, and then the faster wins.
PRESET_RULES = {
    "Draft": {"max_error_ratio": 1.5},
    "Medium": {"max_error_ratio": 1.05},
    "High": {"max_time_ratio": 3.0},
}
EQUAL_TIME = 0.15
EQUAL_ERROR = 0.02

# The time that decides: CPU seconds of the bake (every thread of this process, Cycles' included). On a
# machine shared with other jobs wall time mostly measures the wait for a core; both are in the CSV.
TIME = "bake_cpu_s"

# --auto TOL: Auto against the cheapest hand-picked setting that meets the same tolerance (docs/quality.md,
# "Auto against hand-picked settings"). Auto's tolerance bounds each probe's RMS irradiance error over all
# normals relative to its mean irradiance, so that is scored at the probes themselves (valid ones clear of
# every mesh), over the 12 icosahedron normals (a spherical 5-design: the mean and the RMS of an error up
# to band 2 are exact), randomly turned per probe, PROBE_TURNS times. One turn measures the higher bands'
# error (truncation above order 2, a coarse capture) with scatter, and the largest over 44 probes reads
# high: sphere_light truncated at order 4 has 0.037 at its worst probe over 2000 normals, 0.040-0.044 over
# one turn and 0.038-0.041 over 4 turns (five seeds each).
PROBE_TURNS = 4
AUTO_TRUTH_SAMPLES = 1024  # per pixel, 4 pixels per query: the truth noise must sit well under the tolerance
# Finite differences give the probes the same SH as analytic gradients at 2.6-6x the time: never the cheapest.
AUTO_SKIPPED = (("gradient_mode", "FINITE_DIFFERENCE"),)
# Every combination, tried when no sweep setting meets the tolerance: capture resolution and samples are what
# the sweep's settings lack most there (a small bright source needs fine captures).
EXTRA_CANDIDATES = {"lmax": (8,), "samples": (96, 256), "capture_resolution": (16, 24)}
# "Meets the tolerance", both net of the truth's noise: the target uses every probe (max), which is what
# Auto's tolerance bounds; the quadratic mean over the probes is reported beside it.
AUTO_CRITERIA = {"err_probe_bake_max": "every probe", "err_probe_bake": "RMS over probes"}
AUTO_REPEATS = 2  # more bakes of Auto and of the cheapest setting, for a median CPU time
AUTO_TARGET_RATIO = 1.5  # issue 5: Auto within 1.5x the time of the cheapest hand-picked setting

CSV_COLUMNS = (
    "scene", "knob", "value", "resolution", "probes", "spacing_m", "lmax", "samples", "capture_resolution",
    "gradient_mode", "window", "bake_s", "bake_cpu_s", "err_median", "err_p90", "err_max",
    "min_irradiance", "min_irradiance_rel", "is_default", "pareto", "preset",
)


# --- Pure helpers (tested in tests/test_benchmark_scenes.py) ----------------------------------------


def knob_value(settings, knob):
    """The value of ``knob`` in ``settings`` (grid: 1.0, the factor of the settings' own resolution)."""
    return 1.0 if knob == "grid" else getattr(settings, knob)


def with_knob(settings, knob, value):
    """A copy of ``settings`` with ``knob`` set to ``value`` (grid: the resolution scaled by ``value``)."""
    if knob == "grid":
        return dataclasses.replace(settings, resolution=tuple(max(1, round(n * value)) for n in settings.resolution))
    return dataclasses.replace(settings, **{knob: value})


def sweep(default, values_by_knob):
    """[(knob, value, settings)] varying one knob at a time around ``default``; the default comes first,
    as knob 'default', and is not repeated."""
    runs = [("default", "default", default)]
    seen = {_key(default)}
    for knob, values in values_by_knob.items():
        for value in values:
            settings = with_knob(default, knob, value)
            if _key(settings) not in seen:
                seen.add(_key(settings))
                runs.append((knob, value, settings))
    return runs


def _key(settings):
    return tuple(sorted((name, str(value)) for name, value in settings.to_dict().items()))


def relative_errors(estimate, truth, floor_share=FLOOR_SHARE):
    """Per point ||estimate - truth|| / max(||truth||, floor_share * median ||truth||), RGB rows (N, 3)."""
    estimate, truth = np.asarray(estimate, dtype=np.float64), np.asarray(truth, dtype=np.float64)
    magnitude = np.linalg.norm(truth, axis=-1)
    floor = floor_share * np.median(magnitude)
    return np.linalg.norm(estimate - truth, axis=-1) / np.maximum(magnitude, floor)


def error_summary(errors):
    """(median, p90, max) of per-point relative errors."""
    errors = np.asarray(errors, dtype=np.float64)
    return float(np.median(errors)), float(np.percentile(errors, 90)), float(np.max(errors))


def pareto_front(times, errors):
    """Boolean mask of the points no other point beats: none has time <= and error <= with one strictly less."""
    times, errors = np.asarray(times, dtype=np.float64), np.asarray(errors, dtype=np.float64)
    no_worse = (times[None, :] <= times[:, None]) & (errors[None, :] <= errors[:, None])
    better = (times[None, :] < times[:, None]) | (errors[None, :] < errors[:, None])
    return ~np.any(no_worse & better, axis=1)


def ratios(rows, knob):
    """{value: (time ratio, error ratio)} of ``knob``'s values: geometric means over scenes of the bake time
    and median error relative to the scene's default. The default value counts as (1, 1)."""
    defaults = {row["scene"]: row for row in rows if row["knob"] == "default"}
    by_value = {}
    for row in rows:
        if row["knob"] == knob:
            base = defaults[row["scene"]]
            by_value.setdefault(row["value"], []).append(
                (row[TIME] / base[TIME], row["err_median"] / base["err_median"]))
    result = {value: tuple(float(np.exp(np.mean(np.log(pairs), axis=0)[i])) for i in range(2))
              for value, pairs in by_value.items()}
    if defaults:
        result.setdefault(knob_value(next(iter(defaults.values()))["settings"], knob), (1.0, 1.0))
    return result


def choose_value(value_ratios, max_error_ratio=None, max_time_ratio=None, equal_time=EQUAL_TIME,
                 equal_error=EQUAL_ERROR):
    """A knob's preset value from {value: (t, e)}: with ``max_error_ratio`` the fastest value with e within
    it (times within ``equal_time`` of the fastest tie, the more accurate wins), with ``max_time_ratio``
    the most accurate within that time (errors within ``equal_error`` tie, the faster wins). None when no
    value qualifies."""
    items = list(value_ratios.items())
    if max_error_ratio is not None:
        allowed = [(t, e, value) for value, (t, e) in items if e <= max_error_ratio]
        if not allowed:
            return None
        fastest = min(t for t, _e, _v in allowed)
        return min((item for item in allowed if item[0] <= fastest * (1.0 + equal_time)),
                   key=lambda item: (item[1], item[0]))[2]
    allowed = [(t, e, value) for value, (t, e) in items if t <= max_time_ratio]
    if not allowed:
        return None
    best = min(e for _t, e, _v in allowed)
    return min((item for item in allowed if item[1] <= best * (1.0 + equal_error)), key=lambda item: item[0])[2]


def preset_choices(rows, knobs):
    """{preset: {knob: value}} from PRESET_RULES over the sweep ``rows``; a knob with no qualifying value
    keeps the default."""
    chosen = {}
    for preset, rule in PRESET_RULES.items():
        chosen[preset] = {}
        for knob in knobs:
            value = choose_value(ratios(rows, knob), **rule)
            if value is not None:
                chosen[preset][knob] = value
    return chosen


def icosahedron_normals():
    """The 12 unit vertices of an icosahedron (12, 3): a spherical 5-design."""
    phi = (1.0 + np.sqrt(5.0)) / 2.0
    vertices = []
    for a in (-1.0, 1.0):
        for b in (-phi, phi):
            vertices += [(0.0, a, b), (a, b, 0.0), (b, 0.0, a)]
    vertices = np.array(vertices)
    return vertices / np.linalg.norm(vertices, axis=1, keepdims=True)


def probe_normals(count, rng, turns=None):
    """(count, 12 turns, 3): the icosahedron's normals turned by ``turns`` (default PROBE_TURNS)
    independent uniform random rotations per probe, each turn's 12 consecutive."""
    turns = PROBE_TURNS if turns is None else turns
    quaternions = rng.normal(size=(count, turns, 4))
    w, x, y, z = np.moveaxis(quaternions / np.linalg.norm(quaternions, axis=-1, keepdims=True), -1, 0)
    rotations = np.stack([
        np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)], axis=-1),
        np.stack([2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)], axis=-1),
        np.stack([2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], axis=-1)], axis=-2)
    return np.einsum("ntab,kb->ntka", rotations, icosahedron_normals()).reshape(count, 12 * turns, 3)


def probe_rms_errors(estimate, truth):
    """Auto's error measure per probe from (n, k, 3) RGB irradiance at k normals each: the RMS over the
    normals of the luminance error, over the mean luminance of the truth. Returns (n,)."""
    estimate = np.asarray(estimate, dtype=np.float64) @ LUMINANCE
    truth = np.asarray(truth, dtype=np.float64) @ LUMINANCE
    return np.sqrt(np.mean((estimate - truth) ** 2, axis=1)) / np.mean(truth, axis=1)


def pooled_rms(errors):
    """The quadratic mean of per-probe errors: what a tolerance met by every probe bounds."""
    return float(np.sqrt(np.mean(np.square(errors))))


def cheapest_meeting(rows, tolerance, error_key="err_probe_bake"):
    """The row of least TIME whose ``error_key`` is within ``tolerance``; None when none is."""
    meeting = [row for row in rows if row[error_key] <= tolerance]
    return min(meeting, key=lambda row: row[TIME]) if meeting else None


def extra_candidates(default, grid=EXTRA_CANDIDATES):
    """[(knob, value, settings)]: every combination of ``grid``'s values on ``default`` (knob 'extra')."""
    runs = [("extra", {}, default)]
    for knob, values in grid.items():
        runs = [("extra", dict(value, **{knob: item}), with_knob(settings, knob, item))
                for _, value, settings in runs for item in values]
    return runs


def write_csv(path, rows, columns=CSV_COLUMNS):
    """Write ``rows`` (dicts) with ``columns`` to ``path``; floats with 6 significant digits."""
    with open(path, "w", newline="") as handle:
        writer = csv.DictWriter(handle, fieldnames=columns, extrasaction="ignore")
        writer.writeheader()
        for row in rows:
            writer.writerow({key: _cell(row.get(key, "")) for key in columns})


def _cell(value):
    if isinstance(value, dict):
        return ";".join(f"{key}={_cell(item)}" for key, item in value.items())
    if isinstance(value, float):
        return f"{value:.6g}"
    if isinstance(value, tuple):
        return "x".join(str(v) for v in value)
    return value


# --- Measurement ----------------------------------------------------------------------------------


@contextlib.contextmanager
def silenced_stdout():
    """Blender's per-render log lines go to the C stdout; hide them while baking."""
    sys.stdout.flush()
    saved = os.dup(1)
    with open(os.devnull, "w") as devnull:
        os.dup2(devnull.fileno(), 1)
    try:
        yield
    finally:
        sys.stdout.flush()
        os.dup2(saved, 1)
        os.close(saved)


class SceneBench:
    """One built scene with its held-out points, their truth, and the bake-and-score routine."""

    def __init__(self, name, points, truth_samples, seed=7, truth=None):
        """Build scene ``name`` in a fresh file and place ``points`` held-out points (the same for the same
        ``seed``); their truth is rendered with ``truth_samples``, unless ``truth`` (from an earlier
        SceneBench of this scene and seed, whose file has since been reset) is given."""
        from benchmarks import scenes
        from sh_probes_truth.plane import plane_truth

        self.scene = common.fresh_scene()
        self.built = scenes.build(name, self.scene)
        self.name = name
        rng = np.random.default_rng(seed)
        self.points = scenes.free_points(self.scene, self.built.volume, points, rng)
        self.normals = scenes.random_normals(points, rng)
        self.search_normals = scenes.random_normals(NORMALS_PER_POINT, rng)
        self.truth_seconds = 0.0
        if truth is None:
            started = time.perf_counter()
            with silenced_stdout():
                truth = plane_truth(self.scene, self.points, self.normals, samples=truth_samples, with_error=True)
            self.truth_seconds = time.perf_counter() - started
        self.truth, self.truth_error = truth
        self.truth_noise = float(np.median(relative_errors(self.truth + self.truth_error, self.truth)))

    def bake(self, settings):
        from sh_probes_addon.blender.bake import bake_volume

        timing = common.Timing()
        with silenced_stdout():
            result = timing.run(bake_volume, self.scene, self.built.volume, settings)
        self.last_report = result.report
        return result.volume, timing.wall, timing.cpu

    def add_probe_truth(self, volume, samples, seed=11):
        """Truth for Auto's error measure at ``volume``'s valid probes that keep clear of every mesh, at
        12 icosahedron normals in PROBE_TURNS turns each (``probe_normals``); ``score`` then adds err_probe_rms."""
        from benchmarks import scenes
        from sh_probes_truth.plane import plane_truth

        positions = volume.probe_positions().reshape(-1, 3)
        kept = (volume.probe_state.reshape(-1) != INVALID) & scenes.clear_of_meshes(self.scene, positions)
        self.probe_points = positions[kept]
        self.probe_normal_sets = probe_normals(len(self.probe_points), np.random.default_rng(seed))
        count = self.probe_normal_sets.shape[1]
        started = time.perf_counter()
        with silenced_stdout():
            truth, error = plane_truth(self.scene, np.repeat(self.probe_points, count, axis=0),
                                       self.probe_normal_sets.reshape(-1, 3), samples=samples, with_error=True)
        self.probe_truth_seconds = time.perf_counter() - started
        self.probe_truth = truth.reshape(-1, count, 3)
        # The truth's own noise in the same measure, per probe: the error floor any bake is scored with.
        self.probe_truth_noises = probe_rms_errors(self.probe_truth + error.reshape(-1, count, 3), self.probe_truth)
        self.probe_truth_noise = pooled_rms(self.probe_truth_noises)

    def score(self, knob, value, settings):
        volume, wall, cpu = self.bake(settings)
        median, p90, worst = error_summary(relative_errors(volume.irradiance(self.points, self.normals), self.truth))
        probes = volume.probe_positions().reshape(-1, 3)
        everywhere = np.concatenate([self.points, probes])
        query_points = np.repeat(everywhere, len(self.search_normals), axis=0)
        query_normals = np.tile(self.search_normals, (len(everywhere), 1))
        lowest = float(volume.irradiance(query_points, query_normals).min())
        cells = 2.0 * np.asarray(self.built.volume.scale) * self.built.volume.empty_display_size / np.asarray(
            settings.resolution)
        return {
            "scene": self.name, "knob": knob, "value": value, "settings": settings,
            "resolution": tuple(settings.resolution), "probes": int(np.prod(settings.resolution)),
            "spacing_m": float(np.max(cells)), "lmax": settings.lmax, "samples": settings.samples,
            "capture_resolution": settings.capture_resolution, "gradient_mode": settings.gradient_mode,
            "window": settings.window, "bake_s": wall, "bake_cpu_s": cpu,
            "err_median": median, "err_p90": p90, "err_max": worst, "min_irradiance": lowest,
            "min_irradiance_rel": lowest / float(np.median(np.linalg.norm(self.truth, axis=1))),
            "is_default": knob == "default", "pareto": False, "preset": "",
            **self._probe_score(volume),
        }

    def _probe_score(self, volume):
        if not hasattr(self, "probe_truth"):
            return {}
        count = self.probe_normal_sets.shape[1]
        estimate = volume.irradiance(np.repeat(self.probe_points, count, axis=0), self.probe_normal_sets.reshape(-1, 3))
        errors = probe_rms_errors(estimate.reshape(-1, count, 3), self.probe_truth)
        # The truth's noise adds in quadrature to the bake's error; take it out so a tolerance is judged on the bake.
        bake = removed_in_quadrature(errors, self.probe_truth_noises)
        return {"err_probe_rms": pooled_rms(errors), "err_probe_max": float(errors.max()),
                "err_probe_bake": pooled_rms(bake), "err_probe_bake_max": float(bake.max())}


def mark_pareto(rows):
    for name in {row["scene"] for row in rows}:
        mine = [row for row in rows if row["scene"] == name]
        for row, front in zip(mine, pareto_front([r[TIME] for r in mine], [r["err_median"] for r in mine])):
            row["pareto"] = bool(front)


def plot(rows, path):
    try:
        import matplotlib
    except ImportError:
        print("matplotlib is missing, so no plot: install it with "
              "`.venv/bin/pip install -r requirements-bench.txt`", file=sys.stderr)
        return False
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = sorted({row["scene"] for row in rows})
    knobs = list(dict.fromkeys(row["knob"] for row in rows if row["knob"] not in ("default", "preset")))
    colours = dict(zip(knobs, plt.cm.tab10.colors))
    figure, axes = plt.subplots(1, len(names), figsize=(5.5 * len(names), 4.8), squeeze=False)
    for axis, name in zip(axes[0], names):
        mine = [row for row in rows if row["scene"] == name]
        for knob in knobs:
            chosen = [row for row in mine if row["knob"] == knob]
            axis.scatter([r[TIME] for r in chosen], [r["err_median"] for r in chosen], s=22, color=colours[knob],
                         label=knob)
            for r in chosen:
                label = "x".join(map(str, r["resolution"])) if knob == "grid" else str(r["value"])
                axis.annotate(label, (r[TIME], r["err_median"]), fontsize=6, xytext=(3, 2), textcoords="offset points")
        front = sorted((r for r in mine if r["pareto"]), key=lambda r: r[TIME])
        axis.step([r[TIME] for r in front], [r["err_median"] for r in front], where="post", color="black",
                  linewidth=1.0, label="Pareto front")
        for r in mine:
            if r["is_default"]:
                axis.scatter([r[TIME]], [r["err_median"]], s=160, facecolors="none", edgecolors="black",
                             linewidths=1.5, label="default")
            if r["preset"]:
                axis.scatter([r[TIME]], [r["err_median"]], marker="*", s=120, color="gold", edgecolors="black",
                             zorder=5)
                axis.annotate(r["preset"], (r[TIME], r["err_median"]), fontsize=8, xytext=(4, -10),
                              textcoords="offset points")
        log_axes(axis, name, "median relative irradiance error")
    save_figure(plt, figure, axes, path)
    return True


def log_axes(axis, title, ylabel):
    """A trade-off panel's axes: log time against log error, with a grid."""
    axis.set_xscale("log")
    axis.set_yscale("log")
    axis.set_xlabel("bake time (CPU s)")
    axis.set_ylabel(ylabel)
    axis.set_title(title)
    axis.grid(True, which="both", alpha=0.3)


def save_figure(plt, figure, axes, path):
    """The legend on the first panel, then the figure written to ``path`` and closed."""
    axes[0][0].legend(fontsize=7, loc="best")
    figure.tight_layout()
    figure.savefig(path, dpi=110)
    plt.close(figure)


def preset_table(rows):
    """Markdown: one line per preset, its settings and, per scene, bake time / median / p90 error."""
    presets = [row for row in rows if row["preset"]]
    names = list(dict.fromkeys(row["scene"] for row in presets))
    body = []
    for preset in PRESET_RULES:
        mine = {row["scene"]: row for row in presets if row["preset"] == preset}
        if not mine:
            continue
        first = next(iter(mine.values()))
        s = first["settings"]
        described = (f"order {s.lmax}, {s.samples} spp, capture {s.capture_resolution}, {s.gradient_mode}, "
                     f"window {s.window}, grid x{first['value'].get('grid', 1.0)}")
        total = sum(row[TIME] for row in mine.values())
        worst = max(row["err_median"] for row in mine.values())
        body.append([preset, described] + [
            f"{mine[name][TIME]:.2f} s / {mine[name]['err_median']:.3f} / {mine[name]['err_p90']:.3f}"
            for name in names] + [f"{total:.2f} s / {worst:.3f}"])
    return common.markdown_table(["preset", "settings"] + [f"{name}: CPU time / median / p90" for name in names]
                                 + ["all: total CPU time / worst median"], body)


def summary_table(rows):
    body = [[row["scene"], row["knob"],
             row["value"] if row["knob"] != "grid" else "x".join(map(str, row["resolution"])),
             f"{row['bake_s']:.2f}", f"{row['bake_cpu_s']:.2f}", f"{row['err_median']:.4f}", f"{row['err_p90']:.4f}",
             f"{row['err_max']:.3f}",
             f"{row['min_irradiance']:.4g}", "*" if row["pareto"] else ""] for row in rows if row["knob"] != "preset"]
    return common.markdown_table(["scene", "knob", "value", "wall s", "CPU s", "median", "p90", "max", "min E",
                                  "Pareto"], body)


def describe(settings):
    return (f"order {settings.lmax}, {settings.samples} spp, capture {settings.capture_resolution}, "
            f"{settings.gradient_mode}, window {settings.window}, grid {'x'.join(map(str, settings.resolution))}")


def run_auto(names, tolerance, values, points, truth_samples):
    """Per scene: Auto at ``tolerance`` and the sweep's settings (then EXTRA_CANDIDATES until every
    AUTO_CRITERIA has a setting that meets it), all scored at the probes; returns (rows, summaries), one
    summary per scene and criterion."""
    rows, summaries = [], []
    candidate_values = {knob: tuple(v for v in knob_values if (knob, v) not in AUTO_SKIPPED)
                        for knob, knob_values in values.items()}
    for name in names:
        bench = SceneBench(name, points, truth_samples)
        warm_up, _, _ = bench.bake(bench.built.settings)  # untimed; Auto keeps its grid, so its probes are these
        bench.add_probe_truth(warm_up, AUTO_TRUTH_SAMPLES)
        print(f"{name}: truth at {len(bench.probe_points)} probes x {bench.probe_normal_sets.shape[1]} normals, "
              f"{AUTO_TRUTH_SAMPLES} spp x 4 px, "
              f"{bench.probe_truth_seconds:.1f} s, its own noise {bench.probe_truth_noise:.4f} in Auto's measure",
              flush=True)
        auto = bench.score("auto", tolerance, dataclasses.replace(bench.built.settings, quality="AUTO",
                                                                  tolerance=tolerance))
        report = bench.last_report
        plan = report["auto"]
        auto.update(auto_order=plan["order"]["chosen"], auto_samples=plan.get("samples", {}).get("used_max", 0),
                    auto_capture=plan.get("resolution", {}).get("chosen_max", bench.built.settings.capture_resolution),
                    auto_gradients=plan.get("gradients", {}).get("kept"), renders=report["renders"],
                    timings=report["timings"], probe_truth_noise=bench.probe_truth_noise)
        rows.append(auto)
        print(f"  auto {auto[TIME]:6.2f} s CPU  probe RMS {auto['err_probe_rms']:.4f} "
              f"(bake {auto['err_probe_bake']:.4f}, "
              f"max {auto['err_probe_bake_max']:.4f})  median {auto['err_median']:.4f}  "
              f"order {auto['auto_order']}, {auto['auto_samples']} samples per direction at capture "
              f"{auto['auto_capture']}, gradients "
              f"{auto['auto_gradients']}, {auto['renders']} renders, wall timings {report['timings']}, noise "
              f"{plan.get('samples')}, "
              f"resolution { {k: v for k, v in plan.get('resolution', {}).items() if k != 'chunks'} }, "
              f"skipped {plan['skipped']}", flush=True)
        mine = []
        for runs in (sweep(bench.built.settings, candidate_values), extra_candidates(bench.built.settings)):
            for knob, value, settings in runs:
                mine.append(bench.score(knob, value, settings))
                row = mine[-1]
                print(f"  {knob:18s} {str(value):26s} {row[TIME]:6.2f} s CPU  probe RMS {row['err_probe_rms']:.4f} "
                      f"(bake {row['err_probe_bake']:.4f}, max {row['err_probe_bake_max']:.4f})  "
                      f"median {row['err_median']:.4f}", flush=True)
                if knob == "extra" and all_met(mine, tolerance):  # the extras come roughly cheapest first
                    break
            if all_met(mine, tolerance):
                break
        rows += mine
        cheapest = {key: cheapest_meeting(mine, tolerance, key) for key in AUTO_CRITERIA}
        # One CPU time jitters by ~30% under load: the ratios compare medians.
        retime([auto] + list({id(row): row for row in cheapest.values() if row is not None}.values()), bench)
        for key, row in cheapest.items():
            summaries.append({"scene": name, "criterion": AUTO_CRITERIA[key], "auto": auto, "cheapest": row,
                              "ratio": auto[TIME] / row[TIME] if row else float("nan"), "error_key": key,
                              "auto_meets": auto[key] <= tolerance})
    return rows, summaries


def all_met(rows, tolerance):
    return all(cheapest_meeting(rows, tolerance, key) is not None for key in AUTO_CRITERIA)


def retime(rows, bench, repeats=AUTO_REPEATS):
    """Bake each row's settings ``repeats`` more times, interleaved, and set its TIME to the median CPU time."""
    times = [[row[TIME]] for row in rows]
    for _ in range(repeats):
        for row, seen in zip(rows, times):
            seen.append(bench.bake(row["settings"])[2])
    for row, seen in zip(rows, times):
        row[TIME], row["bake_cpu_all"] = float(np.median(seen)), seen


def auto_table(summaries, tolerance):
    body = []
    for item in summaries:
        auto, cheapest, key = item["auto"], item["cheapest"], item["error_key"]
        body.append([
            item["scene"], item["criterion"], f"{auto['probe_truth_noise']:.4f}",
            f"order {auto['auto_order']}, {auto['auto_samples']} spp, capture {auto['auto_capture']}",
            f"{auto[TIME]:.2f}",
            f"{auto[key]:.4f}",
            f"{auto['err_median']:.4f}", common.verdict(item["auto_meets"]),
            describe(cheapest["settings"]) if cheapest else "none", f"{cheapest[TIME]:.2f}" if cheapest else "-",
            f"{cheapest[key]:.4f}" if cheapest else "-", f"{cheapest['err_median']:.4f}" if cheapest else "-",
            f"{item['ratio']:.2f}", common.verdict(item["ratio"] <= AUTO_TARGET_RATIO),
            " ".join(f"{t:.2f}" for t in auto["bake_cpu_all"]) + " / "
            + " ".join(f"{t:.2f}" for t in (cheapest or {}).get("bake_cpu_all", []))])
    return common.markdown_table(
        ["scene", "meets means", "truth noise (RMS)", "Auto chose", "Auto CPU s", "Auto error", "Auto median at points",
         f"Auto <= {tolerance:g}", "cheapest hand-picked meeting it", "its CPU s", "its error", "its median",
         "ratio", f"<= {AUTO_TARGET_RATIO:g}x", "CPU s of every bake: Auto / cheapest"], body)


AUTO_CSV_COLUMNS = CSV_COLUMNS[:-3] + ("err_probe_rms", "err_probe_bake", "err_probe_max", "err_probe_bake_max",
                                       "auto_order", "auto_samples", "auto_capture", "renders")


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--quick", action="store_true", help="fewer values, points and truth samples (< 5 min)")
    parser.add_argument("--no-eevee", action="store_true", help="skip the EEVEE volume-probe comparison")
    parser.add_argument("--scenes", nargs="+", default=None, help="benchmark scenes (default: all three)")
    parser.add_argument("--out", default="out", help="output folder (default: out)")
    parser.add_argument("--auto", type=float, metavar="TOL", default=None,
                        help="instead of the sweep: Auto at tolerance TOL against the cheapest hand-picked setting "
                             "that meets it, scored at the probes (out/auto.csv)")
    args = parser.parse_args(argv)
    from benchmarks import scenes

    names = args.scenes or list(scenes.SCENES)
    values = QUICK_SWEEP if args.quick else FULL_SWEEP
    points, truth_samples = (64, 512) if args.quick else (256, 2048)
    os.makedirs(args.out, exist_ok=True)
    started = time.perf_counter()
    if args.auto is not None:
        rows, summaries = run_auto(names, args.auto, values, points, truth_samples)
        write_csv(os.path.join(args.out, "auto.csv"), rows, AUTO_CSV_COLUMNS)
        print()
        print(auto_table(summaries, args.auto))
        print(f"\nwrote {os.path.join(args.out, 'auto.csv')}; total {time.perf_counter() - started:.0f} s")
        return
    rows, truths = [], {}
    for name in names:
        bench = SceneBench(name, points, truth_samples)
        truths[name] = (bench.truth, bench.truth_error)
        bench.bake(bench.built.settings)  # warm-up, untimed: a file's first bake pays one-time costs
        print(f"{name}: truth at {points} points, {truth_samples} spp x 4 px, {bench.truth_seconds:.1f} s, "
              f"median relative standard error {bench.truth_noise:.4f}", flush=True)
        for knob, value, settings in sweep(bench.built.settings, values):
            rows.append(bench.score(knob, value, settings))
            row = rows[-1]
            print(f"  {knob:18s} {str(value):18s} {row['bake_s']:6.2f} s wall {row['bake_cpu_s']:6.2f} s CPU  "
                  f"median {row['err_median']:.4f}  "
                  f"p90 {row['err_p90']:.4f}  max {row['err_max']:.3f}  min E {row['min_irradiance']:.4g}", flush=True)

    chosen = preset_choices(rows, list(values))
    for preset, choice in chosen.items():
        print(f"preset {preset}: {choice}", flush=True)
    for name in names:  # each SceneBench reset the file: rebuild the scene, reuse its truth
        bench = SceneBench(name, points, truth_samples, truth=truths[name])
        bench.bake(bench.built.settings)  # warm-up
        for preset, choice in chosen.items():
            settings = bench.built.settings
            for knob, value in choice.items():
                settings = with_knob(settings, knob, value)
            row = bench.score("preset", choice, settings)
            row["preset"] = preset
            rows.append(row)
            print(f"  {name:12s} {preset:6s} {row['bake_s']:6.2f} s wall {row['bake_cpu_s']:6.2f} s CPU  "
                  f"median {row['err_median']:.4f}  "
                  f"p90 {row['err_p90']:.4f}  max {row['err_max']:.3f}", flush=True)
    mark_pareto([row for row in rows if row["knob"] != "preset"])

    csv_path = os.path.join(args.out, "tradeoff.csv")
    write_csv(csv_path, rows)
    plotted = plot(rows, os.path.join(args.out, "tradeoff.png"))
    print()
    print(summary_table(rows))
    print()
    print(preset_table(rows))
    print(f"\nwrote {csv_path}" + (f" and {os.path.join(args.out, 'tradeoff.png')}" if plotted else "")
          + f"; sweep and presets took {time.perf_counter() - started:.0f} s")

    if not args.no_eevee:
        import eevee_compare

        eevee_compare.main(["--out", args.out] + (["--quick"] if args.quick else []))
    print(f"total {time.perf_counter() - started:.0f} s")


if __name__ == "__main__":
    main()
