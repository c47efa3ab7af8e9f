"""Bake settings as a plain dataclass, shared by the UI properties, the CLI and the tests."""

from dataclasses import asdict, dataclass, fields

from . import visibility_grid
from .errors import BakeError
from .lamps import STORAGE_MODES
from .sh.filtering import WINDOW_KINDS as FILTER_WINDOWS

GRADIENT_MODES = ("NONE", "ANALYTIC", "FINITE_DIFFERENCE")
WINDOW_KINDS = tuple(kind.upper() for kind in FILTER_WINDOWS)  # sh.filtering's windows, as settings spell them
LAMP_MODES = ("AUTO",) + STORAGE_MODES  # AUTO: lamps.default_mode, then lamps.limit_on_the_fly
QUALITY_MODES = ("FIXED", "AUTO")  # AUTO: docs/quality.md


@dataclass
class BakeSettings:
    """Everything that decides a bake's result. Defaults are the 'Medium' preset."""

    resolution: tuple = (4, 4, 4)
    lmax: int = 2
    samples: int = 64
    capture_resolution: int = 16  # a probe's tile is capture_resolution x capture_resolution pixels
    gradient_mode: str = "ANALYTIC"
    fd_step: float = 0.15  # finite-difference step, as a fraction of the smallest cell size (docs/quality.md)
    include_lamps: bool = True  # False: indirect only, for engines that add direct light themselves
    lamp_mode: str = "AUTO"  # AUTO: on the fly, the weakest baked beyond lamps.AUTO_ON_THE_FLY_LIMIT
    shadow_rays: int = 16  # rays per probe and soft lamp
    visibility_refinement: tuple = (4, 4, 4)  # on-the-fly lamps' visibility nodes per probe cell and axis
    emissive_lamps: bool = True  # flat emissive rectangles and discs as area lamps (docs/lamps.md)
    window: str = "NONE"
    window_width: float = 0.0  # 0 picks lmax + 1
    validity_threshold: float = 0.25  # back-face hit fraction over which a probe is invalid
    dilation_radius: int = 2
    seed: int = 0
    memory_budget_mb: int = 1024  # bounds the probes of one render batch
    probes_per_render: int = 0  # 0: as many as the memory budget allows; fixed, so the batches never depend on --part
    part: tuple = (0, 1)  # (index, count): bake only this part of the probes (docs/farm.md)
    quality: str = "FIXED"  # AUTO picks order, gradients, samples and model to meet the tolerance
    tolerance: float = 0.02  # AUTO's target for the median relative irradiance error at surfaces

    def __post_init__(self):
        self.resolution = tuple(int(n) for n in self.resolution)
        self.part = tuple(int(n) for n in self.part)
        try:
            self.visibility_refinement = visibility_grid.checked_refinement(self.visibility_refinement)
        except ValueError as error:
            raise BakeError(str(error)) from None
        self.validate()

    def validate(self):
        """Raise BakeError with the reason when a setting is out of range."""
        if len(self.resolution) != 3 or min(self.resolution) < 1:
            raise BakeError(f"resolution must be three integers >= 1, got {self.resolution}")
        if not 0 <= self.lmax <= 32:
            raise BakeError(f"SH order must be between 0 and 32, got {self.lmax}")
        if self.samples < 1:
            raise BakeError(f"samples must be >= 1, got {self.samples}")
        if self.capture_resolution < 2:
            raise BakeError(f"capture resolution must be >= 2, got {self.capture_resolution}")
        for name, value, allowed in (
            ("gradient mode", self.gradient_mode, GRADIENT_MODES),
            ("window", self.window, WINDOW_KINDS),
            ("lamp mode", self.lamp_mode, LAMP_MODES),
            ("quality", self.quality, QUALITY_MODES),
        ):
            if value not in allowed:
                raise BakeError(f"{name} must be one of {', '.join(allowed)}, got {value!r}")
        if not 0.0 < self.fd_step <= 1.0:
            raise BakeError(f"finite-difference step must be in (0, 1] cells, got {self.fd_step}")
        if not 0.0 < self.tolerance < 1.0:  # also refuses NaN
            raise BakeError(f"quality tolerance must be in (0, 1), got {self.tolerance}")
        if not 0.0 <= self.validity_threshold <= 1.0:
            raise BakeError(f"validity threshold must be in [0, 1], got {self.validity_threshold}")
        for name, value, minimum in (
            ("shadow rays", self.shadow_rays, 1),
            ("dilation radius", self.dilation_radius, 0),
            ("window width", self.window_width, 0),
            ("seed", self.seed, 0),
            ("memory budget (MB)", self.memory_budget_mb, 1),
            ("probes per render", self.probes_per_render, 0),
        ):
            if not value >= minimum:  # also refuses NaN
                raise BakeError(f"{name} must be >= {minimum}, got {value}")
        index, count = self.part
        if count < 1 or not 0 <= index < count:
            raise BakeError(f"part must be I/N with 0 <= I < N, got {index}/{count}")

    def to_dict(self):
        """JSON-ready dict (tuples become lists)."""
        return {key: list(value) if isinstance(value, tuple) else value for key, value in asdict(self).items()}

    @classmethod
    def from_dict(cls, data):
        """Inverse of to_dict; unknown keys are ignored so older files still load, and their ``chunk``
        (the name ``part`` had before) is read as ``part``."""
        known = {f.name for f in fields(cls)}
        values = {key: value for key, value in data.items() if key in known}
        if "part" not in values and "chunk" in data:
            values["part"] = data["chunk"]
        return cls(**values)
