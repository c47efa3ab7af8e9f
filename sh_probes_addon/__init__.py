"""sh_probes: spherical-harmonics light-probe volumes for Blender.

Importing the package needs no bpy: the numerical core (``sh``, ``volume``, ``lamps``) runs in
plain Python. ``register()`` pulls in the Blender glue under ``blender/``.
"""

_registered_modules = []


def register():
    from .blender import registration  # here: importing the package needs no bpy

    registration.register()
    _registered_modules.append(registration)


def unregister():
    while _registered_modules:
        _registered_modules.pop().unregister()
