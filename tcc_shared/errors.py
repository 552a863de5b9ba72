"""One exception hierarchy for the project.

Everything a user can fix raises a :class:`TccError` subclass at start-up with a message that names
the problem.  Nothing inside the 1 ms loop raises: faults there are classified and counted instead.
"""


class TccError(Exception):
    """Root of every error tcc-hil raises on purpose."""


class ConfigError(TccError):
    """A configuration value is missing, malformed, out of range or not finite."""


class DbcError(TccError):
    """The DBC file is missing, unreadable or does not define what the contract needs."""


class BusError(TccError):
    """The CAN bus could not be opened or used (wrong interface, missing channel, no rights)."""


class ScenarioError(ConfigError):
    """A scenario file is malformed."""


class DesignError(TccError):
    """A controller or observer design is impossible for the given model (rank, stability)."""
