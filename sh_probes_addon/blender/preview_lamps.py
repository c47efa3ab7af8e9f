"""The node-graph copy of the on-the-fly lamp models of ``lamps.Lamp.direct_irradiance``: per shading
point, each lamp's unshadowed irradiance in closed form (docs/preview.md, "On-the-fly lamps").

Functions take a NodeBuilder and sockets, and return sockets.
"""

import math

from ..lamps import CLIPPED_AREA_SHAPES

__all__ = ["lamp_irradiance", "KINDS", "cap_irradiance", "spot_attenuation", "area_cap", "clipped_polygon_irradiance"]


def lamp_irradiance(nodes, lamp, position, normal):
    """Socket: the unshadowed irradiance of an on-the-fly ``lamp`` (a lamps.Lamp) at the shading point,
    in closed form exactly as ``Lamp.direct_irradiance`` computes it: a uniform cap (or a Dirac) about the
    direction towards the lamp, cut by the normal's horizon, or a rectangle clipped to it; ``KINDS`` holds
    each kind's graph."""
    colour = tuple(float(v) for v in lamp.strength * lamp.emitter_scale())
    return nodes.vector("SCALE", colour, scale=KINDS[lamp.kind](nodes, lamp, position, normal))


def _sun_unit(nodes, lamp, position, normal):
    """A sun's irradiance at unit radiance: a cap of half angle angle / 2, a Dirac when the angle is 0."""
    incident = tuple(float(v) for v in -lamp.emission_direction)
    cosine = nodes.vector("DOT_PRODUCT", normal, incident)
    if lamp.angle == 0.0:
        return nodes.math("MAXIMUM", cosine, 0.0)
    return cap_irradiance(nodes, cosine, math.sin(0.5 * lamp.angle) ** 2)


def _point_unit(nodes, lamp, position, normal):
    """A point lamp's irradiance at unit radiance: a Dirac, a soft-falloff disc or a sphere."""
    offset = nodes.vector("SUBTRACT", tuple(lamp.position), position)
    distance_sq = nodes.vector("DOT_PRODUCT", offset, offset)
    cosine = nodes.vector("DOT_PRODUCT", nodes.vector("NORMALIZE", offset), normal)
    radius_sq = lamp.radius**2
    if lamp.radius == 0.0:  # a Dirac of intensity falling as 1/d^2
        return nodes.math("DIVIDE", nodes.math("MAXIMUM", cosine, 0.0), distance_sq)
    if lamp.soft_falloff:  # a disc facing the point: tan tau = r / d
        return cap_irradiance(nodes, cosine, nodes.math("DIVIDE", radius_sq, nodes.math("ADD", distance_sq, radius_sq)))
    # A sphere: sin tau = r / d outside; inside, light from every direction (E = pi).
    outside = nodes.math("GREATER_THAN", distance_sq, radius_sq)
    sin_sq = nodes.math("MINIMUM", nodes.math("DIVIDE", radius_sq, distance_sq), 1.0)
    return nodes.math("MULTIPLY_ADD", outside, nodes.math("SUBTRACT", cap_irradiance(nodes, cosine, sin_sq), math.pi),
                      math.pi)


def _spot_unit(nodes, lamp, position, normal):
    """A spot: the point lamp's irradiance times the cone factor."""
    return nodes.math("MULTIPLY", _point_unit(nodes, lamp, position, normal), spot_attenuation(nodes, lamp, position))


def _area_unit(nodes, lamp, position, normal):
    """An area lamp, on its emitting side only: a rectangle clipped to the normal's hemisphere, a round
    shape as the cap with its vector irradiance."""
    if lamp.shape in CLIPPED_AREA_SHAPES:
        polygon = [tuple(float(v) for v in vertex) for vertex in lamp.emitter_polygon()]
        unit = clipped_polygon_irradiance(nodes, polygon, position, normal)
    else:
        axis, sin_sq = area_cap(nodes, lamp, position)
        unit = cap_irradiance(nodes, nodes.vector("DOT_PRODUCT", axis, normal), sin_sq)
    offset = nodes.vector("SUBTRACT", position, tuple(lamp.position))
    lit = nodes.math("GREATER_THAN", nodes.vector("DOT_PRODUCT", offset, tuple(lamp.emission_direction)), 0.0)
    return nodes.math("MULTIPLY", unit, lit)


# Each lamp kind's graph, one function per kind as lamps._MODELS has one class per kind.
KINDS = {"SUN": _sun_unit, "POINT": _point_unit, "SPOT": _spot_unit, "AREA": _area_unit}


def cap_irradiance(nodes, cosine, sin_sq):
    """Irradiance of a unit-radiance cap with sin^2(tau) ``sin_sq`` whose axis makes ``cosine`` with the
    normal, the part below the horizon removed: Snyder's closed form, as ``lamp_shapes.cap_irradiance``.
    Divisors are floored so every branch stays finite in float32 (the branches are mixed by 0/1 factors)."""
    sin_tau = nodes.math("SQRT", sin_sq)
    cot_tau = nodes.math("DIVIDE", nodes.math("SQRT", nodes.math("SUBTRACT", 1.0, sin_sq)),
                         nodes.math("MAXIMUM", sin_tau, 1e-12))
    sine = nodes.math("SQRT", nodes.math("MAXIMUM", nodes.math(
        "MULTIPLY_ADD", cosine, nodes.math("MULTIPLY", cosine, -1.0), 1.0), 0.0))
    y = nodes.clamp(nodes.math("DIVIDE", nodes.math("MULTIPLY", cot_tau, nodes.math("MULTIPLY", cosine, -1.0)),
                               nodes.math("MAXIMUM", sine, 1e-12)), -1.0, 1.0)
    root = nodes.math("MULTIPLY", sine, nodes.math("SQRT", nodes.math("MAXIMUM", nodes.math(
        "MULTIPLY_ADD", y, nodes.math("MULTIPLY", y, -1.0), 1.0), 0.0)))
    partial = nodes.math("MULTIPLY_ADD",
                         nodes.math("SUBTRACT", nodes.math("MULTIPLY", cosine, nodes.math("ARCCOSINE", y)),
                                    nodes.math("MULTIPLY", cot_tau, root)),
                         sin_sq, nodes.math("ARCTAN2", root, cot_tau))
    full = nodes.math("MULTIPLY", nodes.math("MULTIPLY", sin_sq, cosine), math.pi)
    above = nodes.math("GREATER_THAN", cosine, sin_tau)  # the whole cap above the horizon
    crossing = nodes.math("MULTIPLY", nodes.math("SUBTRACT", 1.0, above),
                          nodes.math("GREATER_THAN", cosine, nodes.math("MULTIPLY", sin_tau, -1.0)))
    return nodes.math("ADD", nodes.math("MULTIPLY", above, full), nodes.math("MULTIPLY", crossing, partial))


def spot_attenuation(nodes, lamp, position):
    """Cycles' spot cone factor for the direction from the lamp to the point (``Lamp.spot_attenuation``)."""
    local = [nodes.vector("DOT_PRODUCT", nodes.vector("SUBTRACT", position, tuple(lamp.position)), tuple(row))
             for row in lamp.spot_frame()]
    cosine = nodes.math("DIVIDE", local[2], nodes.vector("LENGTH", nodes.combine(*local)))
    cos_half = math.cos(0.5 * lamp.spot_size)
    if lamp.spot_blend == 0.0:
        return nodes.math("GREATER_THAN", cosine, cos_half)
    sharpness = 1.0 / ((1.0 - cos_half) * lamp.spot_blend)
    x = nodes.clamp(nodes.math("MULTIPLY", nodes.math("SUBTRACT", cosine, cos_half), sharpness), 0.0, 1.0)
    return nodes.math("MULTIPLY", nodes.math("MULTIPLY", x, x), nodes.math("MULTIPLY_ADD", x, -2.0, 3.0))


def area_cap(nodes, lamp, position):
    """Axis and sin^2(tau) of the cap with the AREA lamp's vector irradiance (Lambert's formula over the
    emitter polygon of ``Lamp.emitter_polygon``, as lamps.py models it)."""
    polygon = [tuple(float(v) for v in vertex) for vertex in lamp.emitter_polygon()]
    vector = None
    for start, end in zip(polygon, polygon[1:] + polygon[:1]):
        # One edge at a time (see NodeBuilder.after): a round lamp has 64 of them.
        origin = position if vector is None else nodes.after(vector, position)
        a, b = nodes.vector("SUBTRACT", start, origin), nodes.vector("SUBTRACT", end, origin)
        cross = nodes.vector("CROSS_PRODUCT", a, b)
        angle = nodes.math("ARCTAN2", nodes.vector("LENGTH", cross), nodes.vector("DOT_PRODUCT", a, b))
        term = nodes.vector("SCALE", nodes.vector("NORMALIZE", cross), scale=nodes.math("MULTIPLY", angle, 0.5))
        vector = term if vector is None else nodes.vector("ADD", vector, term)
    sin_sq = nodes.clamp(nodes.math("MULTIPLY", nodes.vector("LENGTH", vector), 1.0 / math.pi), 0.0, 1.0 - 1e-9)
    return nodes.vector("NORMALIZE", vector), sin_sq


def clipped_polygon_irradiance(nodes, polygon, position, normal):
    """Irradiance of a unit-radiance convex polygon (vertices as tuples) clipped to the normal's hemisphere,
    branch-free as ``lamp_shapes.clipped_polygon_irradiance``: each edge's part above the tangent plane
    (ends below it moved to the crossing by 0/1 mixes) and one horizon edge from the exit to the entry point."""
    corners = [nodes.vector("SUBTRACT", vertex, position) for vertex in polygon]
    heights = [nodes.vector("DOT_PRODUCT", corner, normal) for corner in corners]
    above = [nodes.math("SUBTRACT", 1.0, nodes.math("LESS_THAN", height, 0.0)) for height in heights]
    total, exits, entries = None, [], []
    for i in range(len(polygon)):
        j = (i + 1) % len(polygon)
        # Blender's Divide gives 0 for 0 / 0: the crossing is then unused or the edge wholly below.
        t = nodes.clamp(nodes.math("DIVIDE", heights[i], nodes.math("SUBTRACT", heights[i], heights[j])), 0.0, 1.0)
        crossing = nodes.mix(corners[i], corners[j], t)
        term = _edge_term(nodes, nodes.mix(crossing, corners[i], above[i]), nodes.mix(crossing, corners[j], above[j]),
                          normal)
        total = term if total is None else nodes.math("ADD", total, term)
        exits.append((nodes.math("MULTIPLY", above[i], nodes.math("SUBTRACT", 1.0, above[j])), crossing))
        entries.append((nodes.math("MULTIPLY", nodes.math("SUBTRACT", 1.0, above[i]), above[j]), crossing))
    total = nodes.math("ADD", total, _edge_term(nodes, nodes.weighted_sum(exits), nodes.weighted_sum(entries), normal))
    return nodes.math("MAXIMUM", nodes.math("MULTIPLY", total, 0.5), 0.0)


def _edge_term(nodes, start, end, normal):
    """theta n . n_e of the edge start -> end: the angle it subtends times the normal's cosine with its plane's."""
    cross = nodes.vector("CROSS_PRODUCT", start, end)
    angle = nodes.math("ARCTAN2", nodes.vector("LENGTH", cross), nodes.vector("DOT_PRODUCT", start, end))
    return nodes.math("MULTIPLY", angle, nodes.vector("DOT_PRODUCT", nodes.vector("NORMALIZE", cross), normal))
