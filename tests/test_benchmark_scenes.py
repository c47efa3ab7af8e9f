"""The benchmark's scene builders build valid scenes, and tradeoff.py's pure helpers (sweep, errors,
Pareto front, preset rules, CSV) are right. No renders."""

import csv
import os
import sys

import numpy as np
import pytest

from sh_probes_addon.settings import BakeSettings

BENCHMARKS = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "benchmarks")
if BENCHMARKS not in sys.path:
    sys.path.append(BENCHMARKS)  # last, so the tests' own `scenes` module still wins for other test files

import common  # noqa: E402
import tradeoff  # noqa: E402

# --- Pure helpers ------------------------------------------------------------------------------------


def test_pareto_front_against_brute_force(rng):
    times, errors = rng.random(200), rng.random(200)
    expected = [not any(times[j] <= times[i] and errors[j] <= errors[i]
                        and (times[j] < times[i] or errors[j] < errors[i]) for j in range(200)) for i in range(200)]
    front = tradeoff.pareto_front(times, errors)
    assert front.tolist() == expected
    # The front is a staircase: sorted by time, its errors strictly fall.
    order = np.argsort(times[front])
    assert np.all(np.diff(errors[front][order]) < 0.0)


def test_pareto_front_small_cases():
    #                                 a    b    c    d (b beats d; duplicates of a both stay)
    assert tradeoff.pareto_front([1.0, 2.0, 3.0, 2.5, 1.0], [0.5, 0.2, 0.1, 0.3, 0.5]).tolist() == [
        True, True, True, False, True]


def test_relative_errors_floor_and_summary():
    truth = np.array([[1.0, 0.0, 0.0], [0.0, 2.0, 0.0], [0.0, 0.0, 3.0], [0.0, 0.0, 0.0]])
    estimate = truth + np.array([[0.1, 0.0, 0.0], [0.0, 0.0, 0.2], [0.3, 0.0, 0.0], [0.0, 0.1, 0.0]])
    errors = tradeoff.relative_errors(estimate, truth, floor_share=0.5)
    # median |truth| is 1.5, so the floor is 0.75: the black point divides by 0.75, not 0.
    np.testing.assert_allclose(errors, [0.1, 0.1, 0.1, 0.1 / 0.75])
    median, p90, worst = tradeoff.error_summary([0.0, 1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 7.0, 8.0, 9.0, 10.0])
    assert (median, worst) == (5.0, 10.0)
    assert p90 == pytest.approx(9.0)


def test_sampling_spread_brackets_the_statistics_and_narrows_with_more_points(rng):
    """The bootstrap 5-95% range of the median and the p90 of uniform errors in [0, 1): it holds the true
    median 0.5 and p90 0.9, and at 16x the points it is about 4x narrower (the range falls as 1/sqrt(N))."""
    def ranges(count):
        cells = common.sampling_spread(rng.uniform(0.0, 1.0, size=count))
        return [tuple(float(value) / 100.0 for value in cell.split("-")) for cell in cells]

    few, many = ranges(100), ranges(1600)
    for (low, high), truth in zip(many, (0.5, 0.9)):
        assert low < truth < high
    for (low_few, high_few), (low_many, high_many) in zip(few, many):
        assert 2.5 < (high_few - low_few) / (high_many - low_many) < 6.5
    assert common.sampling_spread(np.full(50, 0.02)) == ("2.00-2.00", "2.00-2.00")


def test_sweep_varies_one_knob_at_a_time():
    default = BakeSettings(resolution=(4, 4, 2), lmax=2, samples=32)
    runs = tradeoff.sweep(default, {"lmax": (1, 2, 3), "grid": (0.5, 1.0, 2.0), "window": ("NONE", "HANNING")})
    assert [(knob, value) for knob, value, _ in runs] == [
        ("default", "default"), ("lmax", 1), ("lmax", 3), ("grid", 0.5), ("grid", 2.0), ("window", "HANNING")]
    base = default.to_dict()
    for knob, _, settings in runs[1:]:
        changed = {key for key, item in settings.to_dict().items() if item != base[key]}
        assert changed == {"resolution" if knob == "grid" else knob}
    assert runs[3][2].resolution == (2, 2, 1) and runs[4][2].resolution == (8, 8, 4)
    assert tradeoff.with_knob(BakeSettings(resolution=(1, 1, 1)), "grid", 0.5).resolution == (1, 1, 1)


def _row(scene, knob, value, seconds, error, settings=None):
    return {"scene": scene, "knob": knob, "value": value, tradeoff.TIME: seconds, "err_median": error,
            "settings": settings or BakeSettings()}


def test_ratios_and_preset_rules():
    rows = []
    for scene, scale in (("a", 1.0), ("b", 4.0)):  # ratios are per scene, so the scenes' scales cancel
        rows += [_row(scene, "default", "default", 2.0 * scale, 0.1 * scale),
                 _row(scene, "samples", 8, 1.0 * scale, 0.14 * scale),
                 _row(scene, "samples", 16, 1.1 * scale, 0.104 * scale),
                 _row(scene, "samples", 128, 5.0 * scale, 0.06 * scale),
                 _row(scene, "samples", 512, 20.0 * scale, 0.05 * scale)]
    value_ratios = tradeoff.ratios(rows, "samples")
    assert value_ratios[64] == (1.0, 1.0)  # BakeSettings' default samples, from the default row
    np.testing.assert_allclose(value_ratios[8], (0.5, 1.4))
    np.testing.assert_allclose(value_ratios[128], (2.5, 0.6))
    # Draft: 8 and 16 tie on time (within 15%); 16 is the more accurate.
    assert tradeoff.choose_value(value_ratios, max_error_ratio=1.5) == 16
    assert tradeoff.choose_value(value_ratios, max_error_ratio=1.5, equal_time=0.0) == 8
    assert tradeoff.choose_value(value_ratios, max_error_ratio=1.03) == 64
    assert tradeoff.choose_value(value_ratios, max_error_ratio=0.9) == 128
    assert tradeoff.choose_value(value_ratios, max_error_ratio=0.3) is None
    assert tradeoff.choose_value(value_ratios, max_time_ratio=3.0) == 128
    assert tradeoff.choose_value(value_ratios, max_time_ratio=0.1) is None
    assert tradeoff.preset_choices(rows, ["samples"]) == {"Draft": {"samples": 16}, "Medium": {"samples": 16},
                                                          "High": {"samples": 128}}


def test_csv_round_trip(tmp_path):
    rows = [{"scene": "outdoor", "knob": "grid", "value": 2.0, "resolution": (8, 8, 6), "bake_s": 1.23456789,
             "err_median": 0.012345678, "is_default": False, "ignored": "x"},
            {"scene": "room", "knob": "default", "value": "default", "resolution": (4, 4, 3), "bake_s": 2.0,
             "err_median": 0.5, "is_default": True},
            {"scene": "room", "knob": "preset", "value": {"samples": 8, "window": "NONE", "grid": 1.5}}]
    path = tmp_path / "tradeoff.csv"
    tradeoff.write_csv(path, rows)
    with open(path, newline="") as handle:
        read = list(csv.DictReader(handle))
    assert list(read[0]) == list(tradeoff.CSV_COLUMNS)
    assert read[0]["resolution"] == "8x8x6" and read[0]["bake_s"] == "1.23457" and read[0]["err_median"] == "0.0123457"
    assert read[1]["is_default"] == "True" and read[1]["value"] == "default" and read[1]["err_p90"] == ""
    assert "ignored" not in read[0]
    assert read[2]["value"] == "samples=8;window=NONE;grid=1.5"


# --- Scene builders (bpy, no render) -------------------------------------------------------------------


@pytest.mark.parametrize("name", ["outdoor", "room", "sphere_light"])
def test_scene_builds_a_valid_benchmark(blender, name, rng):
    import mathutils

    from benchmarks import scenes

    scene = blender.context.scene
    built = scenes.build(name, scene)
    assert built.name == name
    assert built.volume.type == 'EMPTY' and built.volume.empty_display_type == 'CUBE'
    built.settings.validate()
    assert scene.world is not None
    matrix = np.asarray(built.volume.matrix_world)
    grid_from_world = np.linalg.inv(matrix)

    def local(points):
        return (np.c_[points, np.ones(len(points))] @ grid_from_world.T)[:, :3]

    # The white test sphere sits wholly inside the volume's box.
    corners = np.array([tuple(built.test_object.matrix_world @ mathutils.Vector(c))
                        for c in built.test_object.bound_box])
    assert np.all(np.abs(local(corners)) < 1.0)
    # Held-out points: inside the box, clear of every mesh's bounding box by the margin.
    points = scenes.free_points(scene, built.volume, 200, rng, margin=0.05)
    assert points.shape == (200, 3) and np.all(np.abs(local(points)) <= 0.98 + 1e-9)
    lower, upper = scenes.mesh_boxes(scene)
    assert len(lower) >= 3
    inside = np.all((points[:, None] > lower - 0.05) & (points[:, None] < upper + 0.05), axis=2)
    assert not inside.any()
    assert scenes.clear_of_meshes(scene, points).all() and not scenes.clear_of_meshes(scene, (lower + upper) / 2).any()
    kinds = sorted(obj.data.type for obj in scene.objects if obj.type == 'LIGHT')
    emitters = [obj for obj in scene.objects if obj.type == 'MESH' and any(
        node.type == 'EMISSION' for slot in obj.material_slots if slot.material
        for node in slot.material.node_tree.nodes)]
    expected = {"outdoor": (['SUN'], 0), "room": (['POINT', 'SUN'], 1), "sphere_light": ([], 1)}[name]
    assert (kinds, len(emitters)) == expected


@pytest.mark.blender  # benchmarks.scenes builds scenes, so importing it imports bpy
def test_random_normals_are_unit_and_spread(rng):
    from benchmarks import scenes

    normals = scenes.random_normals(4000, rng)
    np.testing.assert_allclose(np.linalg.norm(normals, axis=1), 1.0, rtol=1e-12)
    assert np.all(np.abs(normals.mean(axis=0)) < 0.05)  # uniform on the sphere: mean ~ 0 (sd 0.009)


# --- Auto against hand-picked settings (--auto) ------------------------------------------------------


def test_probe_normals_are_five_designs(rng):
    """Averages over each turned icosahedron equal the sphere's for every monomial up to degree 5
    (sphere means: x^2 1/3, x^4 1/5, x^2 y^2 1/15, odd ones 0), and the rotations are proper."""
    base = tradeoff.icosahedron_normals()
    assert base.shape == (12, 3)
    np.testing.assert_allclose(np.linalg.norm(base, axis=1), 1.0)
    sets = tradeoff.probe_normals(5, rng, turns=3)
    assert sets.shape == (5, 36, 3) and tradeoff.probe_normals(2, rng).shape == (2, 12 * tradeoff.PROBE_TURNS, 3)
    for normals in sets.reshape(15, 12, 3):
        x, y, z = normals.T
        np.testing.assert_allclose([np.mean(x**2), np.mean(y**4), np.mean(x**2 * z**2)], [1 / 3, 1 / 5, 1 / 15],
                                   atol=1e-12)
        np.testing.assert_allclose([np.mean(x), np.mean(x * y), np.mean(x**3 * y * z), np.mean(y**5)], 0.0, atol=1e-12)
        # A rotation of the icosahedron: the same pairwise angles as the base set.
        np.testing.assert_allclose(np.sort((normals @ normals.T).ravel()), np.sort((base @ base.T).ravel()),
                                   atol=1e-12)
    assert not np.allclose(sets[0, :12], sets[1, :12]) and not np.allclose(sets[0, :12], sets[0, 12:24])


def test_probe_rms_errors_is_autos_measure():
    """E(n) = 1 + 0.3 n_z, estimate off by 0.06 n_x: the RMS over the sphere of 0.06 n_x is 0.06 / sqrt(3)
    and the mean irradiance 1, which the 5-design reproduces exactly; grey light so luminance = value."""
    normals = tradeoff.icosahedron_normals()
    truth = np.repeat((1.0 + 0.3 * normals[:, 2])[:, None], 3, axis=1)
    estimate = truth + 0.06 * normals[:, :1]
    errors = tradeoff.probe_rms_errors(np.stack([estimate, 2.0 * estimate]), np.stack([truth, 2.0 * truth]))
    np.testing.assert_allclose(errors, [0.06 / np.sqrt(3.0)] * 2, rtol=1e-12)  # scale-free
    assert tradeoff.pooled_rms([0.03, 0.04]) == pytest.approx(np.sqrt(0.00125))


def test_cheapest_meeting_and_extra_candidates():
    rows = [{tradeoff.TIME: 3.0, "err_probe_bake": 0.01}, {tradeoff.TIME: 1.0, "err_probe_bake": 0.06},
            {tradeoff.TIME: 2.0, "err_probe_bake": 0.05}]
    assert tradeoff.cheapest_meeting(rows, 0.05) is rows[2]  # within the tolerance counts as meeting it
    assert tradeoff.cheapest_meeting(rows, 0.02) is rows[0]
    assert tradeoff.cheapest_meeting(rows, 0.005) is None
    default = BakeSettings(resolution=(4, 4, 3), lmax=2, samples=32)
    runs = tradeoff.extra_candidates(default, {"lmax": (4, 8), "samples": (96, 256)})
    assert [value for _, value, _ in runs] == [{"lmax": 4, "samples": 96}, {"lmax": 4, "samples": 256},
                                                {"lmax": 8, "samples": 96}, {"lmax": 8, "samples": 256}]
    assert all((s.lmax, s.samples) == (v["lmax"], v["samples"]) and s.resolution == (4, 4, 3) for _, v, s in runs)
