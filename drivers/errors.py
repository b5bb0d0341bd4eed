"""The drivers room's error hierarchy (after python-can's CanInitializationError/...)."""

from prvbench.errors import PrvbenchError


class DriverError(PrvbenchError):
    """Base of every drivers error."""


class ConfigError(DriverError, ValueError):
    """A rig config is invalid; the message names the file, the key and the reason."""


class DaqError(DriverError):
    """A DAQ operation failed."""


class DaqNotAvailableError(DaqError):
    """The chosen backend cannot run on this machine (runtime or device missing)."""


class DaqOverflowError(DaqError):
    """The hardware buffer was overwritten before it was read: samples were lost."""

    def __init__(self, lost: int, message: str = ""):
        self.lost = int(lost)
        super().__init__(message or f"DAQ buffer overflow: {self.lost} samples per channel "
                                    "lost (read too late); the task must be restarted")


class CanGatewayError(DriverError):
    """The CAN gateway cannot be opened or used."""
