"""How messages name the install of one of msapr's optional extras: from a clone, the way
msapr is installed today, and from the package registry once it is published there."""

from __future__ import annotations


def install_hint(extra: str) -> str:
    """The install command of ``extra`` (``s3``, ``export``, ...), both forms in one clause."""
    return (f'pip install -e ".[{extra}]" (from msapr\'s clone; pip install "msapr[{extra}]" '
            "once published)")
