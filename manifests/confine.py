"""The paths a pack names (a manifest row's ``shard``), kept inside the pack: resolved
against its root or URL prefix and refused before anything is opened when they point out.

A pack writes relative ``/``-separated paths under ``shards/`` only, so an absolute path, a
``..`` segment (also percent-encoded, as a server would decode it), a backslash or a scheme
means the manifest was edited or damaged; so does, locally, a link resolving outside the
pack's folder.
"""

from __future__ import annotations

from pathlib import Path
from urllib.parse import unquote

from msapr.config.errors import MsaprError
from msapr.storage.remote import RemotePath


class PackPathError(MsaprError):
    """A manifest names a path outside its pack."""


def _outside(rel: object) -> str | None:
    """Why ``rel`` cannot be a path inside a pack, None when it can (as text goes)."""
    if not isinstance(rel, str) or not rel:
        return "it is empty"
    if "\\" in rel or "\0" in rel or ":" in rel.split("/", 1)[0]:
        return "it is not a relative /-separated path"
    if rel.startswith("/"):
        return "it is absolute"
    segments = rel.split("/") + unquote(rel).split("/")
    if any(s in ("", ".", "..") for s in segments):
        return "it has an empty, '.' or '..' segment"
    return None


def pack_member(root: Path | RemotePath, rel: object, *, manifest: object,
                key: str | None = None) -> Path | RemotePath:
    """``root / rel`` for the path ``rel`` that ``manifest``'s row ``key`` (None: its shard
    index) names, or a :class:`PackPathError` when it lies outside the pack (checked before
    it is opened)."""
    why = _outside(rel)
    path = None
    if why is None:
        path = root / rel
        if isinstance(path, Path) and not path.resolve().is_relative_to(Path(root).resolve()):
            why = f"it resolves to {path.resolve()} (a link out of the pack)"
    if why is not None:
        raise PackPathError(
            f"{manifest}: {'its shard index' if key is None else f'sample {key!r}'} names "
            f"shard {rel!r}, which is outside the pack {root} "
            f"({why}): the pack was tampered with or is damaged; check it with "
            f"`msapr verify {root}` and pack it again")
    return path
