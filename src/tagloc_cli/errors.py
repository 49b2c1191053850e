"""One root error for tagloc and a subclass per area.

Every user-facing problem (bad path, bad file, bad parameter) raises a subclass of
:class:`TaglocError` whose message is one line naming the file, topic or field and what
was expected. The CLI turns these into one line on stderr and exit code 2; anything else
is an internal failure (exit code 1).
"""


class TaglocError(Exception):
    """Root of every error tagloc raises for bad input."""


class LogError(TaglocError):
    """A log file, topic or message that cannot be used."""


class MapError(TaglocError):
    """A map_server YAML or image that cannot be used."""


class TagMapError(TaglocError):
    """A tag map file that cannot be used."""


class ParamError(TaglocError):
    """A parameter with a bad name or value."""

    def __init__(self, message: str, *, param: str | None = None) -> None:
        super().__init__(message)
        #: The parameter's name, when one parameter is to blame (so a caller merging a file and
        #: options can say which of them gave it).
        self.param = param


class EvaluationError(TaglocError):
    """Trajectories or ground truth that cannot be evaluated."""


class SimError(TaglocError):
    """A simulator configuration that cannot be run."""


class OutputError(TaglocError):
    """An output path that cannot be written (exists without --force, unwritable)."""


class CameraError(TaglocError):
    """Camera intrinsics (calibration YAML, CameraInfo) or an image that cannot be used."""


class BatchError(TaglocError):
    """A batch manifest, a tuning space or a compute engine (Ray address) that cannot be used."""


class PlanError(TaglocError):
    """A tag-placement plan that cannot be made: a route off the map or through walls, a camera
    that can never see a wall, a map without free space."""
