"""One error root for the project (python-can style: everything is an SdcError)."""


class SdcError(Exception):
    """Root of every error sdc-hil raises on purpose."""


class ConfigError(SdcError, ValueError):
    """A configuration or scenario file is wrong: names the file, the key and the reason."""

    def __init__(self, source: str, key: str, reason: str) -> None:
        self.source = source
        self.key = key
        self.reason = reason
        where = f"{source}: {key}" if key else source
        super().__init__(f"{where}: {reason}")


class FileError(SdcError, OSError):
    """A file could not be written as asked (not a regular file, no permission): names the
    file and the reason. An OSError too, for the callers that handle those."""


class FrameError(SdcError, ValueError):
    """A CAN frame failed validation (wrong DLC, unknown id, out-of-range value, bad counter)."""


class BusError(SdcError, ConnectionError):
    """The CAN bus could not be opened or used."""


class Interrupted(Exception):
    """A foreground run was stopped by Ctrl-C; raised after its loop ended and the drive was
    disabled. Here, not in runtime.foreground, so the entry point catches it without importing
    the controller stack."""
