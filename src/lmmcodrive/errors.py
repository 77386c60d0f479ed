"""Typed exceptions. Each message is one line a user can act on."""


class LMMCoDriveError(Exception):
    """Base class of every error the library raises on purpose."""


class ConfigError(LMMCoDriveError):
    """A configuration file or value is invalid (the message names the dotted path)."""


class MapError(LMMCoDriveError):
    """An OpenDRIVE map cannot be found, parsed, or used (the message names the file)."""


class RouteError(LMMCoDriveError):
    """No route exists between two points on the lane graph."""


class LMMError(LMMCoDriveError):
    """A call to the large multimodal model failed (after its retries) or cannot be made."""


class ReplayMiss(LMMError):
    """Replay mode met a decision that is not in the record/replay cache."""


class ExperimentError(LMMCoDriveError):
    """An experiment could not finish (a worker died, a Ray task failed); its finished cells are kept."""


def unknown(key: str, what: str, name: object, known) -> ConfigError:
    """The error for a name no registry has, as every registry words it: ``key: unknown <what> 'x'; known: a, b``."""
    return ConfigError(f"{key}: unknown {what} {name!r}; known: {', '.join(known)}")
