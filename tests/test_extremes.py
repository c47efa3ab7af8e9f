"""Numerical stability at the extremes (issue 5), bpy-free: SH orders 0 and 32, degenerate and extreme
volumes, a 1e8 sun-to-sky contrast, a sphere light from its surface to 1e6 radii, the finite-difference
step sweep, non-finite capture pixels and float32 storage."""

import math

import mpmath
import numpy as np
import pytest

from sh_probes_addon import environment, quality, sh
from sh_probes_addon.gradients import finite_difference_gradient
from sh_probes_addon.lamps import Lamp
from sh_probes_addon.settings import BakeSettings
from sh_probes_addon.volume import ProbeVolume, local_from_grid

Y00 = 1.0 / math.sqrt(4.0 * math.pi)


def gauss_sphere(lmax):
    """Directions and weights of a product quadrature exact for every band up to 2 lmax + 1:
    Gauss-Legendre in cos(theta) times 2 lmax + 2 uniform azimuths."""
    nodes, weights = np.polynomial.legendre.leggauss(lmax + 2)
    phi = 2.0 * np.pi * np.arange(2 * lmax + 3) / (2 * lmax + 3)
    z, p = np.meshgrid(nodes, phi, indexing="ij")
    s = np.sqrt(1.0 - z * z)
    directions = np.stack([s * np.cos(p), s * np.sin(p), z], axis=-1).reshape(-1, 3)
    return directions, np.repeat(weights * 2.0 * np.pi / len(phi), len(phi))


def random_rotation(rng):
    q, r = np.linalg.qr(rng.standard_normal((3, 3)))
    q = q * np.sign(np.diag(r))
    return q if np.linalg.det(q) > 0 else -q


# SH orders 0 and 32 ------------------------------------------------------------------------------------


def test_order_0_is_a_single_constant_everywhere(rng):
    directions = rng.standard_normal((50, 3))
    np.testing.assert_allclose(sh.evaluate(directions, 0), Y00, rtol=1e-15)
    constant = sh.project_samples(*gauss_sphere(0)[:1], np.full(len(gauss_sphere(0)[0]), 2.5), gauss_sphere(0)[1], 0)
    np.testing.assert_allclose(constant, [2.5 / Y00], rtol=1e-13)
    np.testing.assert_allclose(sh.rotate(constant, random_rotation(rng)), constant, rtol=1e-15)
    np.testing.assert_allclose(sh.irradiance(constant, directions), math.pi * 2.5, rtol=1e-13)


def test_order_32_evaluates_projects_rotates_and_convolves(rng):
    lmax = 32
    directions, weights = gauss_sphere(lmax)
    basis = sh.evaluate(directions, lmax)
    assert np.all(np.isfinite(basis))
    # Addition theorem per band, at the poles too.
    poles = sh.evaluate(np.array([[0.0, 0.0, 1.0], [0.0, 0.0, -1.0]]), lmax)
    l, _ = sh.degree_order(lmax)
    for band in (0, 17, 32):
        np.testing.assert_allclose((poles[:, l == band] ** 2).sum(axis=1), (2 * band + 1) / (4 * np.pi), rtol=1e-12)
    # Projecting a known band-limited function recovers it (the quadrature is exact to band 65).
    truth = rng.standard_normal(sh.coeff_count(lmax)) / (1.0 + l)
    recovered = sh.project_samples(directions, basis @ truth, weights, lmax)
    np.testing.assert_allclose(recovered, truth, atol=1e-12)
    # Rotation carries a Dirac: rotate(Y(d), R) = Y(R d), to 1e-10 at band 32.
    d = np.array([0.3, -0.4, 0.866])
    rotation = random_rotation(rng)
    np.testing.assert_allclose(sh.rotate(sh.directional(d, lmax), rotation),
                               sh.directional(rotation @ d, lmax), atol=1e-10)
    # Irradiance of a Dirac at order 32 is the clamped cosine within the order's truncation error.
    normals = rng.standard_normal((400, 3))
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    unit = d / np.linalg.norm(d)
    error = sh.irradiance(sh.directional(unit, lmax), normals) - np.maximum(normals @ unit, 0.0)
    assert np.abs(error).max() < 0.01  # measured 8.4e-3 at 400 random normals (the kink at the terminator)
    # Along the Dirac and against it the addition theorem gives E = sum_l A_l (2l+1)/(4 pi) P_l(+-1).
    band = np.arange(lmax + 1)
    per_band = sh.cosine_lobe(lmax) * (2 * band + 1) / (4 * np.pi)
    along = sh.irradiance(sh.directional(unit, lmax), np.stack([unit, -unit]))
    np.testing.assert_allclose(along, [per_band.sum(), (per_band * (-1.0) ** band).sum()], rtol=1e-12, atol=1e-15)


# Degenerate and extreme volumes -------------------------------------------------------------------------


def linear_field_volume(resolution, world_from_grid, rng, lmax=2):
    """A volume holding c(x) = c0 + G x exactly (coefficients and gradients at its probes), and c."""
    count = sh.coeff_count(lmax)
    c0 = rng.standard_normal((count, 3))
    c0[0] += 10.0
    linear = world_from_grid[:3, :3]
    slope = rng.standard_normal((3, count, 3)) / np.linalg.norm(linear, axis=0).max()  # world metres
    volume = ProbeVolume(resolution, world_from_grid, lmax, np.zeros(tuple(resolution) + (count, 3)))
    positions = volume.probe_positions()

    def field(points):
        return c0 + np.einsum("...a,akc->...kc", points, slope)

    coefficients = field(positions)
    gradients = np.broadcast_to(slope, tuple(resolution) + slope.shape)
    return ProbeVolume(resolution, world_from_grid, lmax, coefficients, gradients=gradients), field


def box_points(volume, rng, count=64):
    """Random world points inside the volume's box (grid coordinates -0.5 .. n - 0.5)."""
    grid = rng.uniform(-0.5, 1.0, (count, 3)) * np.asarray(volume.resolution) - 0.0
    grid = np.clip(grid, -0.5, np.asarray(volume.resolution) - 0.5)
    return grid @ volume.world_from_grid[:3, :3].T + volume.world_from_grid[:3, 3]


@pytest.mark.parametrize("case", ["one probe", "flat 8x8x1", "scale 1e-4", "scale 1e4", "rotated sheared"])
def test_linear_lighting_is_reproduced_by_every_volume_shape(case, rng):
    """Gradients make a linear field exact inside the box (Taylor blend of exact expansions), whatever
    the grid: one probe, a flat grid, tiny or huge cells, rotation and shear; float32 storage bounds it."""
    resolution, matrix = {
        "one probe": ((1, 1, 1), np.eye(4)),
        "flat 8x8x1": ((8, 8, 1), np.eye(4)),
        "scale 1e-4": ((3, 2, 4), np.diag([1e-4, 1e-4, 1e-4, 1.0])),
        "scale 1e4": ((3, 2, 4), np.diag([1e4, 1e4, 1e4, 1.0])),
        "rotated sheared": ((3, 4, 2), None),
    }[case]
    if matrix is None:
        shear = np.array([[1.0, 0.6, 0.0, 0.0], [0.0, 1.0, -0.4, 0.0], [0.0, 0.0, 1.0, 0.0], [0.0, 0.0, 0.0, 1.0]])
        rotate = np.eye(4)
        rotate[:3, :3] = random_rotation(rng)
        matrix = rotate @ shear @ np.diag([2.0, 0.5, 1.5, 1.0])
        matrix[:3, 3] = (5.0, -3.0, 1.0)
    world_from_grid = matrix @ local_from_grid(resolution)
    volume, field = linear_field_volume(resolution, world_from_grid, rng)
    points = box_points(volume, rng)
    sampled = volume.sample(points)
    scale = np.abs(field(points)).max()
    np.testing.assert_allclose(sampled, field(points), atol=2e-6 * scale)  # float32 storage: ~1e-7 relative
    irradiance = volume.irradiance(points, rng.standard_normal(points.shape))
    assert np.all(np.isfinite(irradiance))
    # Without gradients a one-probe volume is the probe's value everywhere, inside and far outside.
    if resolution == (1, 1, 1):
        far = points * 1e6
        np.testing.assert_allclose(volume.sample(far, use_gradients=False),
                                   np.broadcast_to(volume.coefficients[0, 0, 0], (len(far),) + sampled.shape[1:]))


# 1e5 sun over a 1e-3 sky: windowing and its cost ---------------------------------------------------------


def test_bright_sun_over_dim_sky_windowed_stays_non_negative_and_reports_its_cost():
    sun = Lamp("SUN", power=1e5, angle=math.radians(0.5), matrix_world=np.eye(4))
    lmax = 4
    coefficients = sun.sh(np.zeros((1, 3)), lmax)[0] + environment.constant_environment((1e-3,) * 3, lmax)
    assert sh.irradiance_minimum(coefficients)[0].min() < -1e3  # the ringing lobe behind the sun
    windowed = sh.window(coefficients, "min_ringing", nonnegative="irradiance")
    cost = quality.window_cost(coefficients, windowed)
    assert cost["min_before"] < -1e3
    assert cost["min_after"] >= -1e-9 * cost["max_before"]  # non-negative to rounding of the bright part
    # The contrast it costs, measured at order 4: the sunlit peak drops by 40% (9.69e4 to 5.81e4) and the
    # side facing away from the sun, truly lit by the sky alone (pi 1e-3), gets 3.19: the windowed
    # contrast is 1.8e4 where the true one is 3.1e7.
    assert 0.35 < cost["peak_loss"] < 0.45
    assert cost["min_after"] > 500.0 * math.pi * 1e-3 and cost["contrast_after"] < 1e-3 * 1e5 / (math.pi * 1e-3)
    assert cost["max_after"] == pytest.approx(cost["max_before"] * (1.0 - cost["peak_loss"]))
    # The mean (L00) is kept exactly: the window only moves energy.
    np.testing.assert_allclose(windowed[0], coefficients[0], rtol=1e-15)


# Sphere light from its surface to 1e6 radii -----------------------------------------------------------


def sphere_solid_angle(distance, radius):
    """Exact solid angle of a sphere seen from outside, in 50-digit arithmetic."""
    mpmath.mp.dps = 50
    d, r = mpmath.mpf(distance), mpmath.mpf(radius)
    return float(2 * mpmath.pi * (1 - mpmath.sqrt(1 - (r / d) ** 2)))


def test_sphere_light_at_inside_and_outside_its_surface_and_far_away():
    radius, lmax = 0.25, 4
    centre = np.zeros(3)

    def at(distance):
        coefficients, gradient = sh.sphere_light(centre, radius, np.array([[0.0, 0.0, -distance]]), lmax)
        return coefficients[0], gradient[0]

    whole, _ = at(radius * (1.0 - 1e-12))
    np.testing.assert_allclose(whole[0], 4.0 * np.pi * Y00, rtol=1e-15)
    np.testing.assert_allclose(whole[1:], 0.0, atol=1e-15)
    np.testing.assert_allclose(at(radius)[0], whole)  # on the surface: the probe is inside the emitter
    # Just outside, the sphere fills the upward hemisphere, and the approach to it is continuous.
    hemisphere = sh.disc([0.0, 0.0, 1.0], np.pi / 2.0, lmax)
    for epsilon in (1e-14, 1e-10, 1e-6):
        np.testing.assert_allclose(at(radius * (1.0 + epsilon))[0], hemisphere, atol=3.0 * math.sqrt(2 * epsilon))
    # Far away: the exact solid angle (no cancellation) and the point-light limit of the gradient.
    for radii in (1e3, 1e6):
        coefficients, gradient = at(radius * radii)
        np.testing.assert_allclose(coefficients[0], sphere_solid_angle(radius * radii, radius) * Y00, rtol=1e-12)
        expected = 2.0 * np.pi * radius**2 / (radius * radii) ** 3 * Y00  # d/dz of pi r^2 / d^2 towards the light
        np.testing.assert_allclose(gradient[2, 0], expected, rtol=3.0 / radii**2 + 1e-12)


def test_sphere_lamp_irradiance_is_continuous_outside_and_exact_inside():
    """Lamp POINT without soft falloff is the sphere: pi L inside, Snyder's cap outside, and 1e6 radii
    away the irradiance of a point lamp of the same power."""
    radius = 0.1
    sphere = Lamp("POINT", power=100.0, radius=radius, soft_falloff=False)
    point = Lamp("POINT", power=100.0, radius=0.0)
    radiance = float(sphere.strength[0] * sphere.emitter_scale())
    up = np.array([[0.0, 0.0, 1.0]])
    inside = sphere.exact_irradiance(np.array([[0.0, 0.0, -0.5 * radius]]), up)
    np.testing.assert_allclose(inside, math.pi * radiance, rtol=1e-12)
    distances = radius * (1.0 + np.array([1e-9, 1e-6, 1e-3]))
    outside = sphere.exact_irradiance(np.stack([np.zeros(3), np.zeros(3), -distances], axis=1), np.repeat(up, 3, 0))
    assert np.all(np.diff(outside[:, 0]) < 0.0)  # falls smoothly away from the surface
    np.testing.assert_allclose(outside[0], math.pi * radiance, rtol=1e-4)  # a full hemisphere facing up
    far = np.array([[0.0, 0.0, -1e6 * radius]])
    np.testing.assert_allclose(sphere.exact_irradiance(far, up), point.exact_irradiance(far, up), rtol=1e-9)
    np.testing.assert_allclose(sphere.sh(far, 2), point.sh(far, 2), rtol=1e-9)


# Finite-difference step --------------------------------------------------------------------------------

# The noisy field model of the step sweep (docs/quality.md, "Finite-difference step"): a probe's L00 of a
# unit-radiance sphere light of radius 0.5 cell whose centre sits 1 cell away, 60 degrees off the
# difference axis x. Each capture is a Monte-Carlo estimate from N uniform directions, N = the default
# samples x capture pixels (64 x 16^2), and the +h and -h captures share their directions (the bake
# renders both with the same seed: common random numbers), stored in float32 like the capture images. With p_A, p_B the
# probabilities of the directions inside one cap but not the other, the central difference has
#   mean      (f(x+h) - f(x-h)) / 2h, whose bias is about h^2 f'''(x) / 6,
#   variance  (4 pi Y00 / 2hN)^2 N (p_A + p_B - (p_A - p_B)^2) + 2 ulp^2 / 12 / (2h)^2,
# the first noise term from directions crossing the light's edge, which grows like 1/h.
FD_RADIUS = 0.5
FD_ANGLE = math.pi / 3.0
FD_DIRECTIONS = BakeSettings().samples * BakeSettings().capture_resolution ** 2


def fd_cap(x):
    """Axis and half angle of the light's cap seen from (x, 0, 0), in 40-digit arithmetic."""
    mpmath.mp.dps = 40
    x = mpmath.mpf(x)
    offset = [mpmath.cos(FD_ANGLE) - x, mpmath.sin(FD_ANGLE), mpmath.mpf(0)]
    distance = mpmath.sqrt(sum(t * t for t in offset))
    return [t / distance for t in offset], mpmath.asin(mpmath.mpf(FD_RADIUS) / distance)


def cap_intersection(first, second):
    """Solid angle shared by two caps (axis, half angle), by Gauss-Bonnet on their lens:
    2 (pi - psi) - 2 phi_1 cos a_1 - 2 phi_2 cos a_2."""
    (u1, a1), (u2, a2) = first, second
    gamma = mpmath.acos(sum(p * q for p, q in zip(u1, u2)))
    if gamma <= abs(a1 - a2):
        return 2 * mpmath.pi * (1 - mpmath.cos(min(a1, a2)))
    if gamma >= a1 + a2:
        return mpmath.mpf(0)
    psi = mpmath.acos((mpmath.cos(gamma) - mpmath.cos(a1) * mpmath.cos(a2)) / (mpmath.sin(a1) * mpmath.sin(a2)))
    phi1 = mpmath.acos((mpmath.cos(a2) - mpmath.cos(a1) * mpmath.cos(gamma)) / (mpmath.sin(a1) * mpmath.sin(gamma)))
    phi2 = mpmath.acos((mpmath.cos(a1) - mpmath.cos(a2) * mpmath.cos(gamma)) / (mpmath.sin(a2) * mpmath.sin(gamma)))
    return 2 * (mpmath.pi - psi) - 2 * phi1 * mpmath.cos(a1) - 2 * phi2 * mpmath.cos(a2)


def fd_expected_error(step, truth):
    """RMS error of the model's central difference at ``step`` (cells), relative to the true derivative."""
    plus, minus = fd_cap(step), fd_cap(-step)
    h = mpmath.mpf(step)
    area = [2 * mpmath.pi * (1 - mpmath.cos(a)) for _, a in (plus, minus)]
    shared = cap_intersection(plus, minus)
    p_a, p_b = (area[0] - shared) / (4 * mpmath.pi), (area[1] - shared) / (4 * mpmath.pi)
    y00 = 1 / mpmath.sqrt(4 * mpmath.pi)
    bias = (area[0] - area[1]) * y00 / (2 * h) - truth
    crossing = (4 * mpmath.pi * y00 / (2 * h * FD_DIRECTIONS)) ** 2 * FD_DIRECTIONS * (p_a + p_b - (p_a - p_b) ** 2)
    ulp = float(np.spacing(np.float32(float(area[0] * y00))))
    rounding = 2.0 * ulp**2 / 12.0 / (2.0 * step) ** 2
    return math.sqrt(float(bias**2 + crossing) + rounding) / abs(truth)


def fd_capture(directions, x):
    axis, half_angle = fd_cap(x)
    hits = np.count_nonzero(directions @ np.array([float(t) for t in axis]) >= math.cos(float(half_angle)))
    return np.float32(hits * 4.0 * np.pi / len(directions) * Y00)


def test_finite_difference_error_has_bias_noise_shape_and_default_step_near_its_minimum():
    centre = np.array([math.cos(FD_ANGLE), math.sin(FD_ANGLE), 0.0])
    truth = sh.sphere_light(centre, FD_RADIUS, np.zeros(3), 0)[1][0, 0]
    steps = np.logspace(-6, 0, 25)  # cells (the cell is 1 m here)
    errors = np.array([fd_expected_error(step, truth) for step in steps])
    best = int(np.argmin(errors))
    # Measured: 29 at 1e-6, minimum 0.075 at 0.18 cells, 0.68 at one cell.
    assert errors[0] > 100.0 * errors[best] and errors[-1] > 3.0 * errors[best]
    noise_side = steps < 1e-2
    slope = np.polyfit(np.log(steps[noise_side]), np.log(errors[noise_side]), 1)[0]
    assert -0.55 < slope < -0.45  # the crossing noise: RMS ~ h^(-1/2)
    assert np.all(np.diff(errors[steps > 0.3]) > 0.0)  # the bias side rises
    default = BakeSettings().fd_step
    at_default = fd_expected_error(default, truth)
    assert at_default < 1.1 * errors[best]  # measured 1.04x at 0.15 cells (0.05 cells gave 1.73x)
    assert 0.05 < steps[best] < 0.5

    # The formula is the model's: Monte-Carlo captures through gradients.finite_difference_gradient agree.
    rng = np.random.default_rng(5)
    for step in (default, 0.3):
        samples = []
        for _ in range(64):
            directions = rng.standard_normal((FD_DIRECTIONS, 3))
            directions /= np.linalg.norm(directions, axis=1, keepdims=True)
            plus = np.full((3, 1, 1), fd_capture(directions, step))
            minus = np.full((3, 1, 1), fd_capture(directions, -step))
            samples.append(finite_difference_gradient(plus, minus, step)[0, 0, 0] - truth)
        measured = math.sqrt(np.mean(np.square(samples))) / abs(truth)
        assert measured == pytest.approx(fd_expected_error(step, truth), rel=0.3)


# Non-finite capture pixels --------------------------------------------------------------------------------


def test_fireflies_are_repaired_from_the_other_copy_and_never_propagate(rng):
    copies = rng.uniform(0.5, 1.5, (2, 3, 256, 3))
    broken = copies.copy()
    broken[0, 1, 5, 0] = np.nan
    broken[1, 2, 7, :] = np.inf
    repaired, count, rejected = quality.repair_non_finite(broken)
    assert count == 4 and rejected == []
    assert repaired[0, 1, 5, 0] == copies[1, 1, 5, 0]  # the other copy's estimate of the same pixel
    np.testing.assert_array_equal(repaired[1, 2, 7], copies[0, 2, 7])
    # Lost in both copies: the probe's mean over its finite pixels.
    broken[:, 0, 3, 1] = -np.inf
    repaired, count, rejected = quality.repair_non_finite(broken)
    assert count == 6 and rejected == []
    expected = np.delete(copies[:, 0, :, 1].mean(axis=0), 3).mean()
    assert repaired[0, 0, 3, 1] == pytest.approx(expected) and repaired[1, 0, 3, 1] == pytest.approx(expected)
    assert np.all(np.isfinite(repaired))
    # A probe with more than 1% of its pixels lost everywhere is rejected, not repaired.
    broken[:, 2, :3] = np.nan
    _, _, rejected = quality.repair_non_finite(broken)
    assert rejected == [2]


# float32 storage against float64 compute -------------------------------------------------------------------


def test_float32_storage_round_trip_error_is_bounded(rng, tmp_path):
    """Storing float64 coefficients as float32 and reading them back errs by at most 2^-24 relative per
    value; the irradiance this costs is within 2^-24 times the sum of |A_l c_lm Y_lm|."""
    lmax = 4
    count = sh.coeff_count(lmax)
    coefficients = rng.standard_normal((2, 2, 2, count, 3)) * np.logspace(-3, 5, count)[:, None]
    volume = ProbeVolume((2, 2, 2), local_from_grid((2, 2, 2)), lmax, coefficients)
    path = tmp_path / "volume.exr"
    volume.save(path)
    stored = ProbeVolume.load(path).coefficients.astype(np.float64)
    relative = np.abs(stored - coefficients) / np.abs(coefficients)
    assert relative.max() <= 2.0**-24
    normals = rng.standard_normal((100, 3))
    probe = coefficients[0, 0, 0]
    exact = sh.irradiance(probe, normals)
    stored_irradiance = sh.irradiance(stored[0, 0, 0], normals)
    units = normals / np.linalg.norm(normals, axis=1, keepdims=True)
    bound = 2.0**-24 * np.abs(sh.evaluate(units, lmax) * sh.cosine_lobe(lmax)[sh.degree_order(lmax)[0]]) @ np.abs(probe)
    assert np.all(np.abs(stored_irradiance - exact) <= bound * (1.0 + 1e-9) + 1e-300)
