"""The readers' error: a dataset file that cannot be read as its format says."""

from msapr.config.errors import MsaprError


class SourceError(MsaprError):
    """A dataset file that cannot be read as its format says; names the file and line."""
