"""A read-only folder of files, on disk or inside a zip archive, addressed by posix paths.

Readers walk a dataset through this one interface, so a scene unpacked on disk and the same
scene still inside its official zip (or zip of zips) give the same records, with the same
``source`` paths, differing only in where the bytes are read from.
"""

from __future__ import annotations

import os
from pathlib import Path

from msapr.pipeline.sources import archives
from msapr.pipeline.sources.errors import SourceError


class Tree:
    """Files under one folder. ``rel`` paths are relative to it, ``/``-separated."""

    name: str  # the folder's own name (a scene's name, for a scene folder)

    def entries(self, rel: str = "") -> dict[str, bool]:
        """Names in the folder ``rel`` -> whether each is a folder; ``{}`` if there is none."""
        raise NotImplementedError

    def read(self, rel: str) -> bytes:
        raise NotImplementedError

    def where(self, rel: str = "") -> str:
        """The file as messages name it."""
        raise NotImplementedError

    def locate(self, rel: str) -> tuple[Path, str | None]:
        """``(path, member)`` for :class:`Record`: a file, or an entry of the zip ``path``."""
        raise NotImplementedError

    def sub(self, rel: str) -> Tree:
        raise NotImplementedError

    def zip(self, rel: str) -> Tree:
        """The zip archive at ``rel`` in this tree, opened as a tree."""
        raise NotImplementedError

    def is_file(self, rel: str) -> bool:
        head, _, name = rel.rpartition("/")
        return self.entries(head).get(name) is False

    def is_dir(self, rel: str) -> bool:
        head, _, name = rel.rpartition("/")
        return self.entries(head).get(name) is True


class DirTree(Tree):
    # Paths are joined as strings: pathlib's parsing costs more than reading a pose file.
    def __init__(self, root: Path):
        self.root = Path(root)
        self.name = self.root.name
        self._root = str(self.root)
        self._listings: dict[str, dict[str, bool]] = {}

    def _join(self, rel: str) -> str:
        return os.path.join(self._root, rel) if rel else self._root

    def entries(self, rel: str = "") -> dict[str, bool]:
        got = self._listings.get(rel)
        if got is None:
            try:
                with os.scandir(self._join(rel)) as it:
                    got = {e.name: e.is_dir() for e in it}
            except (FileNotFoundError, NotADirectoryError):
                got = {}
            self._listings[rel] = got
        return got

    def read(self, rel: str) -> bytes:
        with open(self._join(rel), "rb") as f:
            return f.read()

    def where(self, rel: str = "") -> str:
        return self._join(rel)

    def locate(self, rel: str) -> tuple[Path, str | None]:
        return Path(self._join(rel)), None

    def sub(self, rel: str) -> Tree:
        return DirTree(self.root / rel)

    def zip(self, rel: str) -> Tree:
        return ZipTree(self.root / rel)


class ZipTree(Tree):
    """A folder (``prefix``) inside the zip ``path``, or inside its entry ``nested``."""

    def __init__(self, path: Path, nested: str | None = None, prefix: str = "", index=None):
        self.path = Path(path)
        self.nested = nested
        self.prefix = prefix
        base = prefix.rstrip("/") or (nested or self.path.name)
        self.name = base.rsplit("/", 1)[-1].removesuffix(".zip")
        self._index = index

    def _archive(self):
        return archives.open_zip(self.path, self.nested)

    def _dirs(self) -> dict[str, dict[str, bool]]:
        if self._index is None:
            index: dict[str, dict[str, bool]] = {}
            for name in self._archive().namelist():
                parts = name.rstrip("/").split("/")
                for depth in range(len(parts)):
                    folder = "/".join(parts[:depth])
                    is_dir = depth < len(parts) - 1 or name.endswith("/")
                    index.setdefault(folder, {})[parts[depth]] = is_dir
            self._index = index
        return self._index

    def _member(self, rel: str) -> str:
        return self.prefix + rel

    def entries(self, rel: str = "") -> dict[str, bool]:
        return self._dirs().get((self.prefix + rel).rstrip("/"), {})

    def read(self, rel: str) -> bytes:
        return self._archive().read(self._member(rel))

    def locate(self, rel: str) -> tuple[Path, str | None]:
        member = self._member(rel)
        return self.path, member if self.nested is None else f"{self.nested}{archives.SEP}{member}"

    def where(self, rel: str = "") -> str:
        if not rel and not self.prefix:
            return archives.display(self.path, self.nested)
        return archives.display(*self.locate(rel))

    def sub(self, rel: str) -> Tree:
        return ZipTree(self.path, self.nested, f"{self.prefix}{rel}/", self._dirs())

    def zip(self, rel: str) -> Tree:
        if self.nested is not None:
            raise SourceError(
                f"{self.where(rel)}: a zip inside a zip inside a zip is not read; unpack the "
                "outer archive first"
            )
        return ZipTree(self.path, self._member(rel))
