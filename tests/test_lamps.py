"""Lamp models (bpy-free) against brute-force quadrature of their radiance fields, finite differences,
closed-form limits and sign checks. Calibration against Cycles lives in test_lamps_cycles.py."""

import json
import math

import numpy as np
import pytest

from sh_probes_addon import sh
from sh_probes_addon.lamps import Lamp, default_mode, resolve_mode


def translation(x, y, z):
    matrix = np.eye(4)
    matrix[:3, 3] = (x, y, z)
    return matrix


def rotation_x(angle):
    c, s = math.cos(angle), math.sin(angle)
    return np.array([[1, 0, 0, 0], [0, c, -s, 0], [0, s, c, 0], [0, 0, 0, 1.0]])


def rotation_z(angle):
    c, s = math.cos(angle), math.sin(angle)
    return np.array([[c, -s, 0, 0], [s, c, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1.0]])


def scale(x, y, z):
    return np.diag([x, y, z, 1.0])


def frame(axis):
    """Two unit vectors completing ``axis`` to a right-handed orthonormal frame."""
    helper = np.array([1.0, 0, 0]) if abs(axis[0]) < 0.9 else np.array([0, 1.0, 0])
    u = np.cross(axis, helper)
    u /= np.linalg.norm(u)
    return u, np.cross(axis, u)


def cone_quadrature(axis, splits, n_mu=200, n_phi=256):
    """Directions and weights covering the cone about ``axis`` from mu = cos(theta) = 1 down to splits[-1],
    Gauss-Legendre in mu on each interval between consecutive ``splits`` (descending), uniform in phi."""
    u, v = frame(axis)
    nodes, weights = np.polynomial.legendre.leggauss(n_mu)
    edges = [1.0] + list(splits)
    mus, mu_weights = [], []
    for top, bottom in zip(edges[:-1], edges[1:]):
        mus.append(0.5 * (top + bottom) + 0.5 * (top - bottom) * nodes)
        mu_weights.append(0.5 * (top - bottom) * weights)
    mu, mu_weight = np.concatenate(mus), np.concatenate(mu_weights)
    phi = 2.0 * np.pi * (np.arange(n_phi) + 0.5) / n_phi
    sin_theta = np.sqrt(np.maximum(1.0 - mu**2, 0.0))
    directions = (mu[:, None, None] * axis + (sin_theta[:, None] * np.cos(phi))[:, :, None] * u
                  + (sin_theta[:, None] * np.sin(phi))[:, :, None] * v).reshape(-1, 3)
    weight = (mu_weight[:, None] * np.full(n_phi, 2.0 * np.pi / n_phi)).reshape(-1)
    return directions, weight


def project(directions, weights, values, lmax):
    return (weights * values) @ sh.evaluate(directions, lmax)


def ray_hits_sphere(point, directions, center, radius):
    offset = center - point
    along = directions @ offset
    miss_sq = offset @ offset - along**2
    return (along > 0.0) & (miss_sq <= radius**2)


def spot_attenuation_reference(lamp, towards_point):
    """Cycles' spot factor for directions from the lamp (M, 3): smoothstep in the scaled local frame."""
    matrix = lamp.matrix
    local = np.stack([towards_point @ matrix[:3, 0] / np.sum(matrix[:3, 0] ** 2),
                      towards_point @ matrix[:3, 1] / np.sum(matrix[:3, 1] ** 2),
                      -towards_point @ matrix[:3, 2] / np.sum(matrix[:3, 2] ** 2)], axis=-1)
    cosine = local[:, 2] / np.linalg.norm(local, axis=-1)
    half = math.cos(lamp.spot_size / 2)
    x = np.clip((cosine - half) / ((1 - half) * lamp.spot_blend), 0.0, 1.0)
    return x * x * (3 - 2 * x)


def sh_irradiance(lamp, points, normals, lmax):
    """The lamp's irradiance through its SH truncated to band ``lmax``."""
    return sh.irradiance(lamp.sh(points, lmax), normals)


LMAX = 4


# Radiance SH against quadrature ---------------------------------------------------------------------------


def test_sun_disc_sh_matches_quadrature():
    lamp = Lamp("SUN", power=3.0, angle=math.radians(20.0), color=(1.0, 0.5, 0.25),
                matrix_world=rotation_x(0.4) @ rotation_z(0.3))
    incident = lamp.matrix[:3, 2] / np.linalg.norm(lamp.matrix[:3, 2])  # light comes from the lamp's +Z
    cos_half = math.cos(math.radians(10.0))
    directions, weights = cone_quadrature(incident, [cos_half])
    radiance = 3.0 / (math.pi * math.sin(math.radians(10.0)) ** 2)
    expected = project(directions, weights, np.full(len(weights), radiance), LMAX)
    got = lamp.sh(np.zeros((1, 3)), LMAX)[0]
    np.testing.assert_allclose(got[:, 0], expected, atol=1e-10 * expected[0])
    np.testing.assert_allclose(got[:, 2], 0.25 * expected, atol=1e-10 * expected[0])


def test_sun_without_angle_is_a_dirac_of_its_strength():
    lamp = Lamp("SUN", power=2.0, angle=0.0)
    got = lamp.sh(np.zeros((1, 3)), LMAX)[0, :, 0]
    np.testing.assert_allclose(got, 2.0 * sh.evaluate(np.array([0.0, 0.0, 1.0]), LMAX), rtol=1e-12)


@pytest.mark.parametrize("soft_falloff", [False, True])
def test_point_sh_matches_quadrature(soft_falloff):
    center = np.array([0.3, -0.2, 1.1])
    radius = 0.4
    lamp = Lamp("POINT", power=100.0, radius=radius, soft_falloff=soft_falloff, matrix_world=translation(*center))
    point = np.array([0.1, 0.2, -0.3])
    offset = center - point
    distance = np.linalg.norm(offset)
    axis = offset / distance
    if soft_falloff:  # Cycles' disc of radius r facing the point
        cos_edge = distance / math.hypot(distance, radius)
    else:
        cos_edge = math.sqrt(distance**2 - radius**2) / distance
    directions, weights = cone_quadrature(axis, [cos_edge, cos_edge - 0.05])
    if soft_falloff:
        t = distance / (directions @ axis)
        hits = np.linalg.norm(point + t[:, None] * directions - center, axis=-1) <= radius
    else:
        hits = ray_hits_sphere(point, directions, center, radius)
    radiance = 100.0 / (4 * math.pi**2 * radius**2)
    expected = project(directions, weights, radiance * hits, LMAX)
    got = lamp.sh(point[None], LMAX)[0, :, 0]
    np.testing.assert_allclose(got, expected, atol=1e-9 * expected[0])


def test_point_inside_its_sphere_is_a_constant_environment():
    lamp = Lamp("POINT", power=10.0, radius=0.5, soft_falloff=False)
    got = lamp.sh(np.array([[0.1, 0.0, 0.2]]), 2)[0, :, 0]
    radiance = 10.0 / (4 * math.pi**2 * 0.25)
    expected = np.zeros(9)
    expected[0] = radiance * math.sqrt(4 * math.pi)
    np.testing.assert_allclose(got, expected, atol=1e-12 * radiance)


def test_spot_sh_is_the_sphere_times_the_cone_and_close_to_cycles_per_ray_cone():
    center = np.array([0.0, 0.0, 2.0])
    lamp = Lamp("SPOT", power=50.0, radius=0.05, soft_falloff=False, spot_size=math.radians(60), spot_blend=0.5,
                matrix_world=translation(*center) @ rotation_x(0.2))
    point = np.array([0.8, 0.0, 0.0])
    offset = center - point
    distance = np.linalg.norm(offset)
    axis = offset / distance
    cos_edge = math.sqrt(distance**2 - lamp.radius**2) / distance
    directions, weights = cone_quadrature(axis, [cos_edge, cos_edge - 0.01])
    hits = ray_hits_sphere(point, directions, center, lamp.radius)
    radiance = 50.0 / (4 * math.pi**2 * lamp.radius**2)
    centre_cone = spot_attenuation_reference(lamp, -axis[None])[0]
    assert 0.05 < centre_cone < 0.95  # inside the blend, where the cone factor varies
    expected = project(directions, weights, radiance * centre_cone * hits, LMAX)
    got = lamp.sh(point[None], LMAX)[0, :, 0]
    np.testing.assert_allclose(got, expected, atol=1e-9 * expected[0])
    # Cycles evaluates the cone per sampled direction: in the blend, with r/d = 0.023, that differs by 1%.
    per_ray = project(directions, weights, radiance * spot_attenuation_reference(lamp, -directions) * hits, LMAX)
    assert abs(per_ray[0] - got[0]) < 1.5e-2 * got[0]


def test_spot_cone_follows_non_uniform_scale():
    lamp = Lamp("SPOT", radius=0.0, spot_size=math.radians(40), spot_blend=0.3, matrix_world=scale(3.0, 1.0, 1.0))
    directions = np.array([[0.2, 0.0, -1.0], [0.0, 0.2, -1.0], [0.5, 0.0, -1.0], [0.0, 0.5, -1.0]])
    np.testing.assert_allclose(lamp.spot_attenuation(directions), spot_attenuation_reference(lamp, directions),
                               atol=1e-14)
    factor = lamp.spot_attenuation(directions)
    assert factor[2] > factor[3]  # stretched along x: the cone reaches further that way


def area_quadrature(lamp, n=64):
    """Points (M, 3) on an AREA lamp's true emitter and their area weights (Gauss-Legendre; polar for round)."""
    matrix = lamp.matrix
    size_v = lamp.size_y if lamp.shape in ("RECTANGLE", "ELLIPSE") else lamp.size
    nodes, weights = np.polynomial.legendre.leggauss(n)
    if lamp.shape in ("DISK", "ELLIPSE"):
        rho = 0.5 * (nodes + 1)
        phi = 2 * np.pi * (np.arange(4 * n) + 0.5) / (4 * n)
        x = (0.5 * lamp.size * rho[:, None] * np.cos(phi)).ravel()
        y = (0.5 * size_v * rho[:, None] * np.sin(phi)).ravel()
        area = (0.5 * weights * rho)[:, None] * np.full(4 * n, 2 * np.pi / (4 * n)) * (0.25 * lamp.size * size_v)
    else:
        x = (0.5 * lamp.size * nodes[:, None] * np.ones(n)).ravel()
        y = (0.5 * size_v * np.ones(n)[:, None] * nodes).ravel()
        area = (weights[:, None] * weights) * (0.25 * lamp.size * size_v)
    world = np.stack([x, y, np.zeros_like(x), np.ones_like(x)], axis=-1) @ matrix[:3].T
    jacobian = np.linalg.norm(np.cross(matrix[:3, 0], matrix[:3, 1]))
    return world, area.ravel() * jacobian


def area_truth(lamp, point, normal=None, lmax=LMAX):
    """(SH of the true emitter's radiance, irradiance for ``normal``) at ``point`` by quadrature over its surface."""
    samples, weights = area_quadrature(lamp)
    offset = samples - point
    distance = np.linalg.norm(offset, axis=-1)
    directions = offset / distance[:, None]
    emission = lamp.matrix[:3, 2] / -np.linalg.norm(lamp.matrix[:3, 2])
    solid_angle = weights * np.maximum(-(directions @ emission), 0.0) / distance**2
    radiance = lamp.power / (math.pi * lamp.emitter_area())
    coeffs = radiance * project(directions, solid_angle, np.ones(len(weights)), lmax)
    irradiance = None if normal is None else radiance * np.sum(solid_angle * np.maximum(directions @ normal, 0.0))
    return coeffs, irradiance


AREA_LAMPS = [
    Lamp("AREA", power=80.0, shape="SQUARE", size=1.0, matrix_world=translation(0, 0, 1.5)),
    Lamp("AREA", power=80.0, shape="RECTANGLE", size=1.5, size_y=0.5,
         matrix_world=translation(0.3, 0, 1.2) @ rotation_x(0.5) @ rotation_z(0.3)),
    Lamp("AREA", power=80.0, shape="DISK", size=0.8, matrix_world=translation(-0.2, 0.4, 1.0) @ scale(1.0, 1.5, 1.0)),
    Lamp("AREA", power=80.0, shape="ELLIPSE", size=1.2, size_y=0.6,
         matrix_world=translation(0, 0.2, 0.8) @ rotation_x(-0.3) @ scale(-1.0, 1.0, 1.0)),
]


@pytest.mark.parametrize("lamp", AREA_LAMPS, ids=lambda lamp: lamp.shape)
def test_area_sh_keeps_the_emitters_first_moment_and_approximates_the_rest(lamp):
    point = np.array([0.1, -0.1, 0.0])
    truth, _ = area_truth(lamp, point)
    got = lamp.sh(point[None], LMAX)[0, :, 0]
    # Bands 0 and 1 (solid angle and vector irradiance) are kept, the round shapes to their 64-gon's accuracy.
    np.testing.assert_allclose(got[:4], truth[:4], atol=3e-5 * truth[0])
    # Higher bands are the cap's, not the shape's: L2 irradiance stays within 2.5% of the true shape's L2.
    normals = np.random.default_rng(7).normal(size=(200, 3))
    difference = sh.irradiance(got[:9], normals) - sh.irradiance(truth[:9], normals)
    assert np.max(np.abs(difference)) < 0.025 * np.max(sh.irradiance(truth[:9], normals))


def test_area_lamp_is_one_sided():
    lamp = AREA_LAMPS[0]
    behind = np.array([[0.0, 0.0, 2.0], [0.2, 0.1, 1.5]])
    assert np.all(lamp.sh(behind, 2) == 0.0)
    assert np.all(lamp.exact_irradiance(behind, np.tile([0.0, 0.0, -1.0], (2, 1))) == 0.0)


# Exact irradiance ------------------------------------------------------------------------------------------


@pytest.mark.parametrize("tilt_degrees", [0.0, 50.0, 80.0, 95.0, 120.0])
def test_cap_irradiance_matches_quadrature_across_the_horizon(tilt_degrees):
    half = math.radians(25.0)
    lamp = Lamp("SUN", power=1.0, angle=2 * half)
    tilt = math.radians(tilt_degrees)
    normal = np.array([math.sin(tilt), 0.0, math.cos(tilt)])
    directions, weights = cone_quadrature(np.array([0, 0, 1.0]), [math.cos(half)], n_mu=400, n_phi=2048)
    radiance = 1.0 / (math.pi * math.sin(half) ** 2)
    expected = np.sum(weights * radiance * np.maximum(directions @ normal, 0.0))
    got = lamp.exact_irradiance(np.zeros((1, 3)), normal[None])[0, 0]
    assert abs(got - expected) < 1e-5
    if tilt_degrees == 0.0:
        assert abs(got - 1.0) < 1e-12  # Cycles' sun: strength = irradiance at normal incidence


@pytest.mark.parametrize("lamp", AREA_LAMPS, ids=lambda lamp: lamp.shape)
@pytest.mark.parametrize("normal", [(0.0, 0.0, 1.0), (0.7, 0.0, 0.3), (0.0, 1.0, 0.05)])
def test_area_exact_irradiance_matches_quadrature(lamp, normal):
    point = np.array([0.1, -0.1, 0.0])
    normal = np.array(normal) / np.linalg.norm(normal)
    _, expected = area_truth(lamp, point, normal)
    got = lamp.exact_irradiance(point[None], normal[None])[0, 0]
    assert abs(got - expected) < 2e-4 * lamp.power / lamp.emitter_area()


@pytest.mark.parametrize("lamp", AREA_LAMPS, ids=lambda lamp: lamp.shape)
def test_area_sh_irradiance_is_exact_where_the_normal_sees_the_whole_lamp(lamp):
    point = np.array([[0.1, -0.1, 0.0]])
    centre = lamp.position - point[0]
    normal = (centre / np.linalg.norm(centre))[None]
    exact = lamp.exact_irradiance(point, normal)[0, 0]
    assert abs(sh_irradiance(lamp, point, normal, 12)[0, 0] - exact) < 5e-3 * exact


ROUND_LAMPS = [lamp for lamp in AREA_LAMPS if lamp.shape in ("DISK", "ELLIPSE")]
RECTANGLE_LAMPS = [lamp for lamp in AREA_LAMPS if lamp.shape in ("SQUARE", "RECTANGLE")]


@pytest.mark.parametrize("lamp", ROUND_LAMPS, ids=lambda lamp: lamp.shape)
def test_round_direct_irradiance_is_exact_where_the_normal_sees_the_whole_lamp(lamp):
    """The on-the-fly model of a round lamp (a unit cap with the emitter's vector irradiance) is n . V
    wherever the whole emitter is above the horizon; measured across the horizon it stays within 6.1% of
    the peak."""
    point = np.array([[0.1, -0.1, 0.0]])
    centre = lamp.position - point[0]
    towards = (centre / np.linalg.norm(centre))[None]
    exact = lamp.exact_irradiance(point, towards)[0, 0]
    assert abs(lamp.direct_irradiance(point, towards)[0, 0] - exact) <= 1e-6 * exact  # 64-gon against 1024-gon
    normals = np.random.default_rng(2).normal(size=(300, 3))
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    points = np.repeat(point, len(normals), axis=0)
    direct, exact = lamp.direct_irradiance(points, normals)[:, 0], lamp.exact_irradiance(points, normals)[:, 0]
    assert np.abs(direct - exact).max() <= 0.065 * exact.max()
    assert np.all(direct >= 0.0) and np.all(direct[normals @ towards[0] < -0.9] == 0.0)


def rectangle_corner_irradiance(width, height, distance):
    """Irradiance at unit radiance, normal facing the rectangle, from a parallel rectangle [0, width] x
    [0, height] at ``distance`` above the point's foot at its corner (the form-factor closed form times pi);
    odd in width and in height, so signed sides add and subtract corners."""
    a, b = width / distance, height / distance
    return 0.5 * (a / math.hypot(1, a) * math.atan(b / math.hypot(1, a))
                  + b / math.hypot(1, b) * math.atan(a / math.hypot(1, b)))


def rectangle_quadrature_irradiance(lamp, point, normal, count=3000):
    """Irradiance at ``point`` for ``normal`` by the midpoint rule over the lamp's rectangle (count^2 cells),
    the light below the horizon removed per cell."""
    matrix = lamp.matrix
    width, height = lamp.emitter_size
    centres = (np.arange(count) + 0.5) / count - 0.5
    emission = lamp.emission_direction
    total = 0.0
    for row in np.array_split(np.arange(count), 10):
        x, y = np.meshgrid(centres * width, centres[row] * height, indexing="ij")
        local = np.stack([x.ravel(), y.ravel(), np.zeros(x.size), np.ones(x.size)], axis=-1)
        offset = local @ matrix[:3].T - point
        distance_sq = np.einsum("mi,mi->m", offset, offset)
        cosine_lamp = np.maximum(-(offset @ emission), 0.0) / np.sqrt(distance_sq)
        cosine_normal = np.maximum(offset @ normal, 0.0) / np.sqrt(distance_sq)
        total += np.sum(cosine_lamp * cosine_normal / distance_sq)
    cell = width * height / count**2 * np.linalg.norm(np.cross(matrix[:3, 0], matrix[:3, 1]))
    return total * cell * lamp.power / (math.pi * lamp.emitter_area())


def test_rectangle_direct_irradiance_is_the_closed_form_where_the_normal_sees_the_whole_lamp():
    lamp = Lamp("AREA", power=3.0, shape="RECTANGLE", size=1.2, size_y=0.7, matrix_world=translation(0.1, -0.2, 1.5))
    feet = np.array([[0.0, 0.0], [0.5, 0.1], [1.3, -0.9], [-2.0, 0.4]])  # under the lamp and beside it
    points = np.column_stack([feet, np.zeros(len(feet))])
    got = lamp.direct_irradiance(points, np.tile([0.0, 0.0, 1.0], (len(feet), 1)))[:, 0]
    x0, x1, y0, y1 = 0.1 - 0.6, 0.1 + 0.6, -0.2 - 0.35, -0.2 + 0.35
    radiance = lamp.power / (math.pi * lamp.emitter_area())
    corner = rectangle_corner_irradiance
    expected = [radiance * (corner(x1 - x, y1 - y, 1.5) - corner(x0 - x, y1 - y, 1.5)
                            - corner(x1 - x, y0 - y, 1.5) + corner(x0 - x, y0 - y, 1.5)) for x, y in feet]
    np.testing.assert_allclose(got, expected, rtol=1e-10)


@pytest.mark.parametrize("lamp", RECTANGLE_LAMPS, ids=lambda lamp: lamp.shape)
def test_rectangle_direct_irradiance_across_the_horizon_matches_quadrature(lamp):
    """A normal whose horizon cuts the emitter: the clipped rectangle against the midpoint rule, where the
    cap (still the SH model) is off by more than 1%."""
    point = lamp.position + 0.4 * lamp.emission_direction + np.array([0.05, -0.05, 0.0])
    centre = lamp.position - point
    sideways = np.cross(centre, [0.0, 1.0, 0.0])
    normal = sideways / np.linalg.norm(sideways) - 0.3 * centre / np.linalg.norm(centre)
    normal /= np.linalg.norm(normal)
    expected = rectangle_quadrature_irradiance(lamp, point, normal)
    got = lamp.direct_irradiance(point[None], normal[None])[0, 0]
    assert abs(got - expected) < 1e-6 * expected
    assert abs(got - lamp.exact_irradiance(point[None], normal[None])[0, 0]) < 1e-12 * expected
    cap = sh_irradiance(lamp, point[None], normal[None], 24)[0, 0]
    assert abs(cap - expected) > 0.01 * expected


@pytest.mark.parametrize("lamp", RECTANGLE_LAMPS, ids=lambda lamp: lamp.shape)
def test_rectangle_direct_irradiance_is_the_clipped_polygon_everywhere(lamp):
    rng = np.random.default_rng(5)
    points = np.column_stack([rng.uniform(-1.5, 1.5, 500), rng.uniform(-1.5, 1.5, 500), rng.uniform(-0.5, 1.4, 500)])
    normals = rng.normal(size=(500, 3))
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    direct, exact = lamp.direct_irradiance(points, normals)[:, 0], lamp.exact_irradiance(points, normals)[:, 0]
    assert np.count_nonzero(exact) > 100
    np.testing.assert_allclose(direct, exact, rtol=1e-9, atol=1e-12 * exact.max())


def test_rectangle_direct_irradiance_at_the_horizon_edge_cases():
    lamp = Lamp("AREA", power=1.0, shape="SQUARE", size=1.0, matrix_world=translation(0, 0, 1))
    origin = np.zeros((1, 3))
    half = np.array([[1.0, 1.0, 0.0]]) / math.sqrt(2.0)  # two vertices exactly on the horizon: half the square
    expected = rectangle_quadrature_irradiance(lamp, origin[0], half[0])
    assert abs(lamp.direct_irradiance(origin, half)[0, 0] - expected) < 1e-6 * expected
    touching = np.array([[1.0, 1.0, -1.0]]) / math.sqrt(3.0)  # one vertex on the horizon, the rest below
    below = np.array([[0.3, 0.0, -1.0]]) / math.hypot(0.3, 1.0)
    assert lamp.direct_irradiance(np.vstack([origin, origin]), np.vstack([touching, below]))[:, 0].tolist() == [0, 0]
    in_plane = np.array([[2.0, 0.0, 1.0], [0.2, 0.1, 1.0]])  # in the emitter's plane, beside and on it
    towards = np.array([[-1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    assert lamp.direct_irradiance(in_plane, towards)[:, 0].tolist() == [0, 0]
    grazing = lamp.direct_irradiance(np.array([[2.0, 0.0, 1.0 - 1e-9], [2.0, 0.0, 0.5]]), towards[[0, 0]])[:, 0]
    assert 0.0 < grazing[0] < 1e-6 * grazing[1]


DIRECT_LAMPS = [
    Lamp("SUN", power=2.0, angle=math.radians(20.0)),
    Lamp("POINT", power=50.0, radius=0.3, matrix_world=translation(0, 0, 1.0)),
    Lamp("POINT", power=50.0, radius=0.3, soft_falloff=False, matrix_world=translation(0, 0, 0.8)),
    Lamp("SPOT", power=50.0, radius=0.2, spot_size=math.radians(70.0), spot_blend=0.4,
         matrix_world=translation(0.2, 0, 1.0)),
]


@pytest.mark.parametrize("lamp", DIRECT_LAMPS, ids=lambda lamp: lamp.kind)
def test_direct_irradiance_is_the_limit_of_the_truncated_sh(lamp):
    """Snyder's closed form against the zonal SH series: the series converges to it band by band
    (measured max error over the peak: 5-6% at order 2, 4e-5 to 8e-5 at order 48)."""
    normals = np.random.default_rng(1).normal(size=(400, 3))
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    points = np.zeros((len(normals), 3))
    direct = lamp.direct_irradiance(points, normals)[:, 0]
    peak = direct.max()
    errors = [np.abs(sh_irradiance(lamp, points, normals, lmax)[:, 0] - direct).max() / peak for lmax in (2, 8, 16, 48)]
    assert errors[0] > 0.04  # order 2 truncation is what the closed form removes
    assert errors == sorted(errors, reverse=True) and errors[-1] < 1.5e-4
    np.testing.assert_array_equal(direct, lamp.exact_irradiance(points, normals)[:, 0])


def test_point_irradiance_is_power_over_four_pi_d_squared():
    lamp = Lamp("POINT", power=1000.0, radius=0.1, soft_falloff=False, matrix_world=translation(0, 0, 2.0))
    exact = lamp.exact_irradiance(np.zeros((1, 3)), np.array([[0, 0, 1.0]]))[0, 0]
    assert abs(exact - 1000.0 / (4 * math.pi * 4.0)) < 1e-10
    soft = Lamp("POINT", power=1000.0, radius=0.1, matrix_world=translation(0, 0, 2.0))
    soft_exact = soft.exact_irradiance(np.zeros((1, 3)), np.array([[0, 0, 1.0]]))[0, 0]
    assert abs(soft_exact - 1000.0 / (4 * math.pi * (4.0 + 0.01))) < 1e-10


def test_far_sphere_light_becomes_a_directional_light():
    distance = 1000.0
    axis = np.array([0.48, -0.6, 0.64])
    for soft_falloff in (False, True):
        lamp = Lamp("POINT", power=5000.0, radius=0.2, soft_falloff=soft_falloff,
                    matrix_world=translation(*(distance * axis)))
        got = lamp.sh(np.zeros((1, 3)), 6)[0, :, 0]
        expected = 5000.0 / (4 * math.pi * distance**2) * sh.directional(axis, 6)
        np.testing.assert_allclose(got, expected, rtol=0, atol=1e-6 * expected[0])
        dirac = Lamp("POINT", power=5000.0, radius=0.0, matrix_world=translation(*(distance * axis)))
        np.testing.assert_allclose(dirac.sh(np.zeros((1, 3)), 6)[0, :, 0], expected, rtol=1e-12)


# Gradients -------------------------------------------------------------------------------------------------

GRADIENT_LAMPS = [
    Lamp("SUN", power=2.0, angle=0.3, matrix_world=rotation_x(0.5)),
    Lamp("POINT", power=10.0, radius=0.0, matrix_world=translation(0.3, 0.2, 1.5)),
    Lamp("POINT", power=10.0, radius=0.3, soft_falloff=False, matrix_world=translation(0.3, 0.2, 1.5)),
    Lamp("POINT", power=10.0, radius=0.3, soft_falloff=True, matrix_world=translation(0.3, 0.2, 1.5)),
    Lamp("SPOT", power=10.0, radius=0.1, spot_size=math.radians(70), spot_blend=0.8,
         matrix_world=translation(0.0, 0.0, 1.5) @ rotation_x(0.4) @ scale(1.0, 2.0, 1.0)),
] + AREA_LAMPS


@pytest.mark.parametrize("lamp", GRADIENT_LAMPS, ids=lambda lamp: f"{lamp.kind}-{lamp.shape}-{lamp.radius}")
def test_sh_gradient_matches_finite_differences(lamp):
    points = np.array([[0.1, -0.2, 0.0], [-0.3, 0.4, 0.3]])
    value, gradient = lamp.sh_and_gradient(points, 3)
    np.testing.assert_array_equal(lamp.sh_gradient(points, 3), gradient)
    np.testing.assert_array_equal(lamp.sh(points, 3), value)
    step = 1e-5
    numeric = np.stack([(lamp.sh(points + step * e, 3) - lamp.sh(points - step * e, 3)) / (2 * step)
                        for e in np.eye(3)], axis=1)
    assert np.max(np.abs(gradient)) > 0.0 or lamp.kind == "SUN"
    np.testing.assert_allclose(gradient, numeric, atol=1e-6 * max(np.max(np.abs(gradient)), 1e-300))


# Signs and frames ------------------------------------------------------------------------------------------


@pytest.mark.parametrize("axis", range(3))
@pytest.mark.parametrize("sign", [1.0, -1.0])
def test_irradiance_lights_the_side_facing_the_lamp(axis, sign):
    towards = np.zeros(3)
    towards[axis] = sign
    # A sun whose -Z points along -towards, so its light arrives from +towards.
    z = towards
    x, y = frame(z)
    matrix = np.eye(4)
    matrix[:3, 0], matrix[:3, 1], matrix[:3, 2] = x, y, z
    sun = Lamp("SUN", power=3.0, angle=math.radians(1.0), matrix_world=matrix)
    point = np.zeros((1, 3))
    facing = sh_irradiance(sun, point, towards[None], 2)[0, 0]
    away = sh_irradiance(sun, point, -towards[None], 2)[0, 0]
    side = sh_irradiance(sun, point, x[None], 2)[0, 0]
    # L2 irradiance of a Dirac: sum_l A_l (2l+1)/(4 pi) P_l(cos) = 17/16 facing, 1/16 away, 3/32 side-on.
    assert abs(facing - 3.0 * 17 / 16) < 1e-3 and abs(away - 3.0 / 16) < 1e-3 and abs(side - 3.0 * 3 / 32) < 1e-3
    lamp = Lamp("POINT", power=100.0, radius=0.1, matrix_world=translation(*(2.0 * towards)))
    assert lamp.exact_irradiance(point, towards[None])[0, 0] > 0.0
    assert lamp.exact_irradiance(point, -towards[None])[0, 0] == 0.0
    facing, away = (sh_irradiance(lamp, point, normal[None], 2)[0, 0] for normal in (towards, -towards))
    assert facing > 10 * abs(away)


def test_sun_shining_down_lights_upward_normals():
    sun = Lamp("SUN", power=1.0, angle=0.0)  # identity: -Z points down
    up, down = np.array([[0, 0, 1.0]]), np.array([[0, 0, -1.0]])
    assert sun.exact_irradiance(np.zeros((1, 3)), up)[0, 0] == 1.0
    assert sun.exact_irradiance(np.zeros((1, 3)), down)[0, 0] == 0.0
    assert sh_irradiance(sun, np.zeros((1, 3)), up, 8)[0, 0] > 0.9
    assert abs(sh_irradiance(sun, np.zeros((1, 3)), down, 8)[0, 0]) < 0.05


def test_colour_power_and_exposure_scale_linearly():
    base = Lamp("POINT", power=10.0, radius=0.2, matrix_world=translation(0, 0, 1))
    tinted = Lamp("POINT", power=10.0, radius=0.2, color=(0.5, 1.0, 2.0), exposure=1.0,
                  matrix_world=translation(0, 0, 1))
    points, normals = np.zeros((1, 3)), np.array([[0, 0, 1.0]])
    ratio = tinted.exact_irradiance(points, normals)[0] / base.exact_irradiance(points, normals)[0]
    np.testing.assert_allclose(ratio, [1.0, 2.0, 4.0], rtol=1e-12)


def test_normalize_off_keeps_radiance_independent_of_size():
    small = Lamp("AREA", power=1.0, size=0.5, normalize=False, matrix_world=translation(0, 0, 1))
    large = Lamp("AREA", power=1.0, size=1.0, normalize=False, matrix_world=translation(0, 0, 1))
    assert small.emitter_scale() == large.emitter_scale() == pytest.approx(1.0 / math.pi)
    assert Lamp("AREA", power=1.0, size=0.5).emitter_scale() == pytest.approx(4.0 / math.pi)


# Modes, validation and serialisation -----------------------------------------------------------------------


def test_default_modes():
    assert {default_mode(kind) for kind in ("SUN", "POINT", "SPOT", "AREA")} == {"ON_THE_FLY"}
    assert resolve_mode("POINT", "AUTO") == "ON_THE_FLY"
    assert resolve_mode("POINT", "BAKED") == "BAKED"
    assert Lamp("AREA").mode == "ON_THE_FLY" and Lamp("SPOT", mode="BAKED").mode == "BAKED"
    with pytest.raises(ValueError, match="lamp_mode"):
        resolve_mode("SUN", "SOMETIMES")


@pytest.mark.parametrize("changes, message", [
    ({"kind": "HEMI"}, "kind"), ({"color": (1, 1)}, "color"), ({"matrix_world": np.eye(3)}, "matrix_world"),
    ({"radius": -1.0}, "radius"), ({"power": float("nan")}, "power"), ({"shape": "STAR"}, "shape"),
    ({"mode": "LATER"}, "mode"), ({"angle": 4.0}, "angle"),
])
def test_invalid_fields_raise_value_error_naming_them(changes, message):
    arguments = dict(kind="POINT") | changes
    with pytest.raises(ValueError, match=message):
        Lamp(**arguments)


def test_invalid_points_raise_value_error():
    lamp = Lamp("POINT", radius=0.1)
    with pytest.raises(ValueError, match="points"):
        lamp.sh(np.zeros(3), 2)
    with pytest.raises(ValueError, match="normals"):
        lamp.direct_irradiance(np.zeros((2, 3)), np.zeros((2, 3)))


@pytest.mark.parametrize("lamp", GRADIENT_LAMPS, ids=lambda lamp: f"{lamp.kind}-{lamp.shape}")
def test_to_dict_round_trips_through_json(lamp):
    data = json.loads(json.dumps(lamp.to_dict(), allow_nan=False))
    again = Lamp.from_dict(data)
    assert again == lamp
    points = np.array([[0.1, 0.2, 0.3]])
    np.testing.assert_array_equal(again.sh(points, 2), lamp.sh(points, 2))
    with pytest.raises(ValueError, match="unknown"):
        Lamp.from_dict(dict(data, colour=[1, 1, 1]))


def test_auto_keeps_the_strongest_lamps_on_the_fly():
    """Point lamps of power 1 to 10 at 1 m above and 1 m beside the probes: the limit keeps the
    strongest on the fly, in place; an already baked lamp stays baked; up to the limit nothing changes."""
    from sh_probes_addon.lamps import limit_on_the_fly

    def point(power, x, mode=""):
        matrix = ((1.0, 0.0, 0.0, x), (0.0, 1.0, 0.0, 0.0), (0.0, 0.0, 1.0, 1.0), (0.0, 0.0, 0.0, 1.0))
        return Lamp("POINT", name=f"p{power}", power=power, matrix_world=matrix, mode=mode)

    positions = np.zeros((3, 3))
    lamps = [point(power, 0.0) for power in (3.0, 10.0, 1.0, 7.0)] + [point(50.0, 1.0, "BAKED")]
    limited = limit_on_the_fly(lamps, positions, limit=2)
    assert [lamp.mode for lamp in limited] == ["BAKED", "ON_THE_FLY", "BAKED", "ON_THE_FLY", "BAKED"]
    assert [lamp.name for lamp in limited] == [lamp.name for lamp in lamps] and lamps[0].mode == "ON_THE_FLY"
    # Distance counts, not power alone: 4 W at 1 m outshines 10 W at sqrt(10) m (1/d^2).
    near, far = point(4.0, 0.0), point(10.0, 3.0)
    assert [lamp.mode for lamp in limit_on_the_fly([far, near], positions, limit=1)] == ["BAKED", "ON_THE_FLY"]
    assert limit_on_the_fly(lamps, positions, limit=4) == lamps
