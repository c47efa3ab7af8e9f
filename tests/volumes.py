"""Synthetic probe volumes shared by the tests: a raw single-machine bake and the parts it splits into."""

import numpy as np

from sh_probes_addon import partition, validity
from sh_probes_addon.lamps import Lamp
from sh_probes_addon.settings import BakeSettings
from sh_probes_addon.volume import ProbeVolume

# Synthetic bakes ---------------------------------------------------------------------------------


def full_volume(rng, resolution=(4, 3, 5), lmax=2, gradients=True, refinement=(1, 1, 1)):
    """A raw single-machine bake before the neighbour steps: random data, a few invalid probes, a few relocated
    ones (random moves), the lamps' visibility random at every node of a grid refined by ``refinement``."""
    shape = tuple(resolution)
    fine = tuple(n * k for n, k in zip(shape, refinement))
    k = (lmax + 1) ** 2
    state = rng.choice([validity.VALID, validity.RELOCATED, validity.INVALID], size=shape, p=[0.7, 0.1, 0.2])
    relocation = np.where((state == validity.RELOCATED)[..., None], rng.normal(scale=0.2, size=shape + (3,)), 0.0)
    world_from_grid = np.array([[0.5, 0.1, 0.0, -1.0], [0.0, 0.7, 0.2, 2.0], [0.0, 0.0, 0.9, 0.5], [0, 0, 0, 1]])
    lamps = [Lamp("POINT", name="bulb", power=40.0, radius=0.1), Lamp("SUN", name="sun", power=3.0, angle=0.01)]
    settings = BakeSettings(resolution=shape, lmax=lmax, dilation_radius=2, probes_per_render=7,
                            visibility_refinement=refinement).to_dict()
    return ProbeVolume(
        resolution=shape,
        world_from_grid=world_from_grid,
        lmax=lmax,
        coefficients=rng.normal(size=shape + (k, 3)),
        gradients=rng.normal(size=shape + (3, k, 3)) if gradients else None,
        backface_fraction=rng.uniform(size=shape),
        probe_state=state,
        relocation=relocation,
        noise=rng.uniform(0.0, 0.1, size=shape),
        lamps=lamps,
        lamp_visibility=rng.uniform(size=(len(lamps),) + fine),
        visibility_refinement=refinement,
        settings=settings,
        metadata={"scene": "Scene", "scene_hash": "5ca1ab1e", "blender_version": "5.0.1"},
    )


def split_into_parts(full, size, count, outside=0.0):
    """The part files a bake split into ``count`` parts of render batches of ``size`` writes; ``outside`` fills
    the probes a part does not cover."""
    total = int(np.prod(full.resolution))
    parts = []
    for index in range(count):
        uncovered = np.ones(total, dtype=bool)
        uncovered[partition.part_probes(full.resolution, size, index, count)] = False
        # A visibility node lies in the cell of probe (node // k) per axis.
        uncovered_nodes = uncovered.reshape(full.resolution)
        for axis, k in enumerate(full.visibility_refinement):
            uncovered_nodes = np.repeat(uncovered_nodes, k, axis=axis)

        def blank(array, fill):
            array = np.array(array)
            array.reshape(total, -1)[uncovered] = fill
            return array

        visibility = np.array(full.lamp_visibility)
        visibility[:, uncovered_nodes] = min(abs(outside), 1.0)

        parts.append(ProbeVolume(
            resolution=full.resolution,
            world_from_grid=full.world_from_grid,
            lmax=full.lmax,
            coefficients=blank(full.coefficients, outside),
            gradients=None if full.gradients is None else blank(full.gradients, outside),
            backface_fraction=blank(full.backface_fraction, min(abs(outside), 1.0)),
            probe_state=blank(full.probe_state, 0),
            relocation=blank(full.relocation, outside),
            noise=blank(full.noise, min(abs(outside), 1.0)),
            lamps=full.lamps,
            lamp_visibility=visibility,
            visibility_refinement=full.visibility_refinement,
            settings=dict(full.settings, part=[index, count]),
            metadata=dict(full.metadata, **partition.part_metadata(full.resolution, size, index, count)),
        ))
    return parts
