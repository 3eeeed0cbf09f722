"""The one exception type for bad input: its message names the file, line or option and says
what to do. The CLI prints it without a traceback and exits with status 2."""


class MsaprError(Exception):
    """Bad input or an impossible request, explained for the user."""
