"""The closed forms the lamp models are built from, bpy-free: uniform caps (their SH, with gradients,
and their irradiance cut by a normal's horizon) and planar polygons (solid angle, Lambert's vector
irradiance, clipping to a hemisphere). ``lamps`` assembles Blender's lamp kinds from them;
docs/lamps.md derives them.
"""

import numpy as np

from . import sh

__all__ = ["polygon_cap_sh", "lobe_sh", "polygon_solid_angle", "vector_irradiance", "clip_to_hemisphere",
           "clipped_polygon_irradiance", "cap_irradiance"]


def polygon_cap_sh(polygon, points, lmax, gradient):
    """SH (N, K) of the cap standing in for a unit-radiance polygon (M, 3) seen from points (N, 3) in front of
    it, and its gradient (N, 3, K) if asked: about the vector irradiance V, with the polygon's solid angle
    Omega as weight and the opening o = 2 (1 - |V| / Omega) that makes band 1 equal |V| Y_1m(V / |V|)."""
    vector, vector_jacobian = vector_irradiance(polygon, points, jacobian=gradient)
    solid_angle, solid_angle_gradient = polygon_solid_angle(polygon, points, gradient=gradient)
    solid_angle = np.maximum(solid_angle, 1e-300)
    length = np.linalg.norm(vector, axis=-1)
    safe_length = np.maximum(length, 1e-300)
    axis = vector / safe_length[:, None]
    opening = np.clip(2.0 * (1.0 - length / solid_angle), 0.0, 2.0)
    derivatives = None
    if gradient:
        length_gradient = np.einsum("na,nab->nb", axis, vector_jacobian)
        axis_jacobian = (vector_jacobian - axis[:, :, None] * length_gradient[:, None, :]) / safe_length[:, None, None]
        opening_gradient = 2.0 * (length[:, None] * solid_angle_gradient
                                  - solid_angle[:, None] * length_gradient) / solid_angle[:, None] ** 2
        derivatives = (axis_jacobian, opening_gradient, solid_angle_gradient)
    return lobe_sh(axis, opening, solid_angle, lmax, derivatives)


def lobe_sh(axis, opening, weight, lmax, derivatives=None):
    """SH (N, K) of uniform caps scaled to total weight ``weight`` (N,), and their gradient (N, 3, K) when
    ``derivatives`` = (d axis (N, 3, 3) [n, i, b], d opening (N, 3), d weight (N, 3)) with respect to the point.

    A cap about unit ``axis`` (N, 3) with opening o = 1 - cos(tau) (N,) and weight W (its solid angle
    2 pi o for unit radiance) has c_lm = W m_l(o) Y_lm(axis), m_l the mean of the Legendre P_l over
    [1 - o, 1], so o = 0 is a Dirac of weight W without any division by the opening;
    d m_l / d o = (P_l(1 - o) - m_l) / o.
    """
    band, _ = sh.degree_order(lmax)
    bands = np.arange(lmax + 1)
    normalisation = 2.0 * np.pi * np.sqrt((2.0 * bands + 1.0) / (4.0 * np.pi))  # 2 pi K_l0
    opening = np.maximum(opening, 1e-200)  # m_l -> 1 as o -> 0; 1e-200 keeps disc_zonal out of underflow
    tau = 2.0 * np.arcsin(np.sqrt(0.5 * opening))
    mean = sh.disc_zonal(tau, lmax) / (normalisation * opening[:, None])  # (N, lmax+1)
    basis = sh.evaluate(axis, lmax)
    profile = weight[:, None] * mean[:, band]
    coefficients = profile * basis
    if derivatives is None:
        return coefficients, None
    axis_jacobian, opening_gradient, weight_gradient = derivatives
    rim = np.stack([np.sin(tau), np.zeros_like(tau), np.cos(tau)], axis=-1)
    legendre = sh.evaluate(rim, lmax)[:, [sh.index(l, 0) for l in bands]] * (2.0 * np.pi / normalisation)  # P_l
    mean_slope = (legendre - mean) / opening[:, None]
    surface = sh.evaluate_gradient(axis, lmax)  # (N, K, 3)
    profile_gradient = (weight_gradient[:, :, None] * mean[:, None, band]
                        + (weight[:, None] * opening_gradient)[:, :, None] * mean_slope[:, None, band])
    gradient = profile_gradient * basis[:, None, :]
    gradient += np.einsum("nki,nib->nbk", surface, axis_jacobian) * profile[:, None, :]
    return coefficients, gradient


def polygon_solid_angle(polygon, points, gradient=True):
    """Solid angle (N,) of a planar polygon (M, 3) from points (N, 3), oriented as in ``vector_irradiance``,
    and (if ``gradient``) its gradient (N, 3) with respect to the point.

    A fan of Van Oosterom-Strackee triangles: tan(omega / 2) = a.(b x c) / (|a||b||c| + (a.b)|c| + (a.c)|b|
    + (b.c)|a|). The gradient is the Biot-Savart sum over the edges: (a x b)(|a| + |b|) / (|a||b|(|a||b| + a.b)).
    """
    a = polygon[None, :, :] - points[:, None, :]  # (N, M, 3)
    length = np.linalg.norm(a, axis=-1)
    first, second, third = a[:, :1], a[:, 1:-1], a[:, 2:]
    l1, l2, l3 = length[:, :1], length[:, 1:-1], length[:, 2:]
    numerator = np.einsum("nmi,nmi->nm", np.broadcast_to(first, second.shape), np.cross(second, third))
    denominator = (l1 * l2 * l3 + np.einsum("nmi,nmi->nm", np.broadcast_to(first, second.shape), second) * l3
                   + np.einsum("nmi,nmi->nm", np.broadcast_to(first, third.shape), third) * l2
                   + np.einsum("nmi,nmi->nm", second, third) * l1)
    solid_angle = 2.0 * np.sum(np.arctan2(numerator, denominator), axis=1)
    if not gradient:
        return solid_angle, None
    b, lb = np.roll(a, -1, axis=1), np.roll(length, -1, axis=1)
    edge = (length + lb) / (length * lb * (length * lb + np.einsum("nmi,nmi->nm", a, b)) + 1e-300)
    gradient = np.einsum("nmi,nm->ni", np.cross(a, b), edge)
    return solid_angle, gradient


def vector_irradiance(polygon, points, jacobian=True):
    """Lambert's vector irradiance V (N, 3) of a unit-radiance planar polygon (M, 3) seen from the points
    (N, 3), and dV/d point (N, 3, 3) [n, i, b]. The vertices must turn clockwise as the points see them
    (counter-clockwise about the direction from the points to the polygon, right-handed), so V points
    towards the polygon.

    V = 1/2 sum_edges theta_e n_e with theta_e the angle the edge subtends and n_e the unit normal of the
    plane through the point and the edge, so E(n) = n . V for a normal that sees the whole polygon.
    """
    a = polygon[None, :, :] - points[:, None, :]  # (N, M, 3)
    b = np.roll(a, -1, axis=1)
    cross = np.cross(a, b)
    sine = np.linalg.norm(cross, axis=-1)  # |a||b| sin(theta)
    cosine = np.einsum("nmi,nmi->nm", a, b)
    theta = np.arctan2(sine, cosine)
    safe = np.maximum(sine, 1e-300)
    normal = cross / safe[..., None]
    vector = 0.5 * np.einsum("nm,nmi->ni", theta, normal)
    if not jacobian:
        return vector, None
    w = a - b
    # d cross / d p = -[w]x ; d sine / d p = w x n ; d cosine / d p = -(a + b).
    theta_gradient = (cosine[..., None] * np.cross(w, normal) + sine[..., None] * (a + b)) / (
        sine**2 + cosine**2 + 1e-300)[..., None]
    skew = np.zeros(w.shape + (3,))
    skew[..., 0, 1], skew[..., 0, 2] = -w[..., 2], w[..., 1]
    skew[..., 1, 0], skew[..., 1, 2] = w[..., 2], -w[..., 0]
    skew[..., 2, 0], skew[..., 2, 1] = -w[..., 1], w[..., 0]
    projector = np.eye(3) - normal[..., :, None] * normal[..., None, :]
    normal_jacobian = -(projector @ skew) / safe[..., None, None]
    jac = 0.5 * (np.einsum("nmi,nmb->nib", normal, theta_gradient) + np.einsum("nm,nmib->nib", theta, normal_jacobian))
    return vector, jac


def clipped_polygon_irradiance(polygon, points, normals):
    """Irradiance (N,) from a unit-radiance convex planar polygon (M, 3), oriented as in ``vector_irradiance``,
    at points (N, 3) with unit normals (N, 3): Lambert's formula over the polygon's part above each normal's
    horizon, exact, for all points at once and without branches.

    Each edge a -> b is replaced by its part above the tangent plane: an end below the plane moves to the
    crossing c = a + t (b - a), t = h_a / (h_a - h_b) with h = n . x (an edge wholly below shrinks to a
    point and adds nothing). A convex polygon crosses the plane at most twice, so one horizon edge joins the
    exit point (the c of the edge going down) to the entry point (the c of the edge coming up); both are
    sums of c weighted by 0/1 steps, zero when nothing crosses. E = max(0, 1/2 sum_e theta_e n . n_e).
    """
    a = polygon[None, :, :] - points[:, None, :]  # (N, M, 3)
    b = np.roll(a, -1, axis=1)
    height_a = np.einsum("nmi,ni->nm", a, normals)
    height_b = np.roll(height_a, -1, axis=1)
    above_a, above_b = height_a >= 0.0, height_b >= 0.0
    drop = height_a - height_b
    t = np.clip(height_a / np.where(drop != 0.0, drop, 1.0), 0.0, 1.0)
    crossing = a + t[..., None] * (b - a)
    exit_point = np.einsum("nm,nmi->ni", (above_a & ~above_b).astype(np.float64), crossing)
    entry_point = np.einsum("nm,nmi->ni", (~above_a & above_b).astype(np.float64), crossing)
    starts = np.concatenate([np.where(above_a[..., None], a, crossing), exit_point[:, None]], axis=1)
    ends = np.concatenate([np.where(above_b[..., None], b, crossing), entry_point[:, None]], axis=1)
    cross = np.cross(starts, ends)
    sine = np.linalg.norm(cross, axis=-1)
    theta = np.arctan2(sine, np.einsum("nmi,nmi->nm", starts, ends))
    along_normal = np.einsum("nmi,ni->nm", cross, normals) / np.maximum(sine, 1e-300)
    return np.maximum(0.5 * np.sum(theta * along_normal, axis=1), 0.0)


def clip_to_hemisphere(polygon, normal):
    """Sutherland-Hodgman clip of a polygon (M, 3), given relative to the point, to n . x >= 0."""
    height = polygon @ normal
    out = []
    count = len(polygon)
    for i in range(count):
        j = (i + 1) % count
        if height[i] >= 0.0:
            out.append(polygon[i])
        if (height[i] >= 0.0) != (height[j] >= 0.0):
            t = height[i] / (height[i] - height[j])
            out.append(polygon[i] + t * (polygon[j] - polygon[i]))
    return np.array(out).reshape(-1, 3)


def cap_irradiance(cosine, tau):
    """Irradiance (N,) from a unit-radiance cap of half angle ``tau`` whose axis makes cosine ``cosine``
    with the normal, the part below the horizon removed (Snyder 1996, exact)."""
    cosine = np.clip(cosine, -1.0, 1.0)
    sine = np.sqrt(np.maximum(1.0 - cosine**2, 0.0))
    sin_tau, cos_tau = np.sin(tau), np.cos(tau)
    full = np.pi * sin_tau**2 * cosine
    # cos(theta) >= sin(tau): the whole cap is above the horizon; cos(theta) <= -sin(tau): all below.
    above = cosine >= sin_tau
    below = cosine <= -sin_tau
    cot_tau = cos_tau / np.maximum(sin_tau, 1e-300)
    y = np.clip(-cot_tau * cosine / np.maximum(sine, 1e-300), -1.0, 1.0)
    root = sine * np.sqrt(1.0 - y**2)
    partial = (cosine * np.arccos(y) - cot_tau * root) * sin_tau**2 + np.arctan2(root, cot_tau)
    return np.where(above, full, np.where(below, 0.0, partial))
