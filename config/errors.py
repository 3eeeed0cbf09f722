"""The one exception type for bad input: its message names the file, line or option and says
what to do. The CLI prints it without a traceback and exits with status 2."""


class MsaprError(Exception):
    """Bad input or an impossible request, explained for the user."""


def not_utf8(path: object, e: UnicodeDecodeError) -> str:
    """What to say about a text file (settings, a table, a list) that does not decode: the
    file, the first byte that is not UTF-8, and what to do."""
    bad = e.object[e.start:e.start + 1].hex() if isinstance(e.object, bytes) else "?"
    return (f"{path}: not UTF-8 text (byte 0x{bad} cannot be decoded); save the file as "
            "UTF-8")
