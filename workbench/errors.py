"""User-facing errors. The CLI turns any :class:`WorkbenchError` into one line on stderr and exit 2."""


class WorkbenchError(Exception):
    """A problem with the user's input or environment, reported without a traceback."""


class ConfigError(WorkbenchError):
    """An invalid recipe, field or override."""


class DataError(WorkbenchError):
    """Missing, malformed or incompatible data on disk."""


class PushError(WorkbenchError):
    """A push the simulator refuses (outside the workspace, too long)."""


class PhysicsError(WorkbenchError):
    """The simulation became unstable (a particle fell through the table or left it)."""
