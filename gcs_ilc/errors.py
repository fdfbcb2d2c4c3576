"""One exception tree for the whole package; imports nothing from it."""


class GcsIlcError(Exception):
    """Base of every error gcs-ilc raises on purpose."""


class MissionError(GcsIlcError, ValueError):
    """A mission file or override is wrong. ``problems`` holds one line per problem,
    each ``FILE:LINE: dotted.field: expected ..., got ...``."""

    def __init__(self, problems):
        if isinstance(problems, str):
            problems = [problems]
        self.problems = list(problems)
        super().__init__("\n".join(self.problems))


class FilterError(GcsIlcError, ValueError):
    """A filter is improper, unstable or otherwise unusable for what was asked."""


class RunFolderError(GcsIlcError, ValueError):
    """A run folder is missing, incomplete or not a gcs-ilc run."""


class LinkError(GcsIlcError):
    """The vehicle link failed: no vehicle, timeout, refused command, lost link."""


class VehicleRefused(LinkError):
    """The vehicle answered a command with a failure result."""

    def __init__(self, what, result):
        self.what = what
        self.result = result
        super().__init__(f"{what}: vehicle answered {result}")


class PilotTookOver(LinkError):
    """The vehicle left the mode the campaign put it in."""


class SafetyAbort(GcsIlcError):
    """A safety rule of the mission stopped the campaign."""


class Terminated(KeyboardInterrupt):
    """SIGTERM (systemd, docker, CI): handled exactly like Ctrl-C (KeyboardInterrupt)."""
