"""The numerics of one render batch of a bake, bpy-free: from the captured radiance of a batch of
probes to their stored SH and gradients.

``CaptureLayout`` fixes a probe's ray directions, solid angles and projection basis (tiled or
panorama capture); ``project_captures`` projects the captures and estimates their noise and analytic
gradients; ``finite_difference_gradients`` turns the shifted captures into gradients;
``add_baked_lamps`` adds the baked lamps' direct light, shadowed by the given visibility;
``apply_window`` applies the settings' de-ringing window. ``blender/bake.py`` calls them in this order.
"""

import numpy as np

from . import capture, sh
from .gradients import analytic_gradient, finite_difference_gradient
from .lamps import add_shadowed_lamps

__all__ = ["CaptureLayout", "project_captures", "finite_difference_gradients", "add_baked_lamps", "apply_window"]


class CaptureLayout:
    """One probe's capture on ``path`` ('TILED' or 'PANORAMA') at ``resolution``: ray directions
    (P, 3), solid angles (P,), projection basis (P, K) for band limit ``lmax``, and the image's
    ``width`` x ``height`` per probe."""

    def __init__(self, path, resolution, lmax):
        self.resolution = resolution
        if path == 'TILED':
            self.width = self.height = resolution
            self.directions = capture.tile_directions(resolution)
            self.solid_angles = np.full(len(self.directions), capture.pixel_solid_angle(resolution))
            self.basis = capture.pixel_basis(resolution, lmax)
        else:
            self.width, self.height = 2 * resolution, resolution
            self.directions = sh.equirect_directions(self.height, self.width).reshape(-1, 3)
            self.solid_angles = sh.equirect_solid_angles(self.height, self.width).ravel()
            self.basis = capture.panorama_basis(self.height, self.width, lmax)


def project_captures(groups, probe_count, lmax, analytic_gradients):
    """SH of a batch of ``probe_count`` probes from its capture ``groups``, [(probe numbers, layout,
    survey, (mean, copy_a, copy_b))] (the groups cover every probe once; a group's captures are
    (n, P, 3) on its ``CaptureLayout``): (coefficients (n, K, 3), noise (n,), gradients (n, 3, K, 3)
    from the geometry pass when ``analytic_gradients``, else None), float64."""
    count = sh.coeff_count(lmax)
    coefficients, noise = np.empty((probe_count, count, 3)), np.empty(probe_count)
    gradient = np.empty((probe_count, 3, count, 3)) if analytic_gradients else None
    for numbers, layout, survey, (mean, copy_a, copy_b) in groups:
        coefficients[numbers] = capture.project(mean, layout.basis)
        noise[numbers] = capture.noise_estimate(copy_a, copy_b, layout.solid_angles)
        if gradient is not None:
            gradient[numbers] = analytic_gradient(layout.directions, layout.solid_angles, mean,
                                                  survey.distances, survey.normals, lmax)
    return coefficients, noise, gradient


def finite_difference_gradients(shifted, basis, step):
    """Gradients (n, 3, K, 3) from the captures ``shifted`` [+x, -x, +y, -y, +z, -z] (each (n, P, 3))
    rendered ``step`` metres either side of the probes, projected on ``basis``."""
    projected = [capture.project(image, basis) for image in shifted]
    plus = np.stack(projected[0::2], axis=1)
    minus = np.stack(projected[1::2], axis=1)
    return finite_difference_gradient(plus, minus, step)


def add_baked_lamps(coefficients, gradient, lamps, visibility, positions, lmax):
    """``coefficients`` (and ``gradient`` unless None) plus the direct light of every baked lamp of
    ``lamps`` (``lamps.Lamp``) at ``positions`` (n, 3), each scaled by its row of ``visibility``
    (len(lamps), n); on-the-fly lamps add nothing (the volume keeps their visibility instead)."""
    baked = [number for number, lamp in enumerate(lamps) if lamp.mode != "ON_THE_FLY"]
    visibility = np.asarray(visibility, dtype=np.float64)
    return add_shadowed_lamps(coefficients, gradient, [lamps[number] for number in baked], visibility[baked],
                              positions, lmax)


def apply_window(coefficients, gradient, settings):
    """The ``settings``' de-ringing window (``window``, ``window_width``) on every probe's SH
    (n, K, 3) and, with the same factors, its gradient (n, 3, K, 3) unless None
    (``sh.window_probes``; min-ringing keeps each probe's radiance non-negative)."""
    coefficients, gradient, _ = sh.window_probes(coefficients, gradient, settings.window,
                                                 settings.window_width or None, nonnegative="radiance")
    return coefficients, gradient
