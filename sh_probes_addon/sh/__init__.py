"""bpy-free spherical-harmonics core (numpy only). See docs/conventions.md."""

from .basis import *  # noqa: F401,F403
from .derivatives import *  # noqa: F401,F403
from .filtering import *  # noqa: F401,F403
from .lights import *  # noqa: F401,F403
from .projection import *  # noqa: F401,F403
from .rotation import *  # noqa: F401,F403
