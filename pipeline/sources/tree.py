"""A read-only folder of files, on disk or inside a zip archive, addressed by posix paths.

Readers walk a dataset through this one interface, so a scene unpacked on disk and the same
scene still inside its official zip (or zip of zips) give the same records, with the same
``source`` paths, differing only in where the bytes are read from.

A tree on disk also keeps its readers inside it: :meth:`Tree.outside` says when a path a
label file names leads out of the tree's top folder (``..``, an absolute path, or a symbolic
link, all resolved), and each reader reports such an image as a bad sample
(:func:`outside_reason`) unless the user allowed it (``--allow-outside-root``). A symbolic
link loop reads as a missing entry, never as an ``OSError``.
"""

from __future__ import annotations

import errno
import os
from pathlib import Path

from msapr.pipeline.sources import archives
from msapr.pipeline.sources.errors import SourceError
from msapr.storage.regular import NotARegularFile, read_regular


class Tree:
    """Files under one folder. ``rel`` paths are relative to it, ``/``-separated."""

    name: str  # the folder's own name (a scene's name, for a scene folder)
    allow_outside: bool = False  # --allow-outside-root: outside() never objects

    def outside(self, rel: str) -> str | None:
        """Where ``rel`` really leads (resolved) when that is outside the tree's top folder
        and the user did not allow it, else None. A zip's entries never leave the zip."""
        return None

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

    def image_fault(self, rel: str) -> str | None:
        """Why the image ``rel`` named by a label file cannot be packed: it leads outside
        the tree (:func:`outside_reason`) or is missing; None when it may be read."""
        real = self.outside(rel)
        if real is not None:
            return outside_reason(self, rel, real)
        if not self.is_file(rel):
            return f"image {self.where(rel)} is missing"
        return None


class DirTree(Tree):
    # Paths are joined as strings: pathlib's parsing costs more than reading a pose file.
    def __init__(self, root: Path, *, top: str | None = None, allow_outside: bool = False):
        self.root = Path(root)
        self.name = self.root.name
        self._root = str(self.root)
        self._listings: dict[str, dict[str, bool]] = {}
        # The folder nothing may leave: the tree a reader was given (sub-trees share it).
        self.top = top if top is not None else os.path.realpath(self._root)
        self.allow_outside = allow_outside

    def _join(self, rel: str) -> str:
        return os.path.join(self._root, rel) if rel else self._root

    def outside(self, rel: str) -> str | None:
        if self.allow_outside:
            return None
        real = os.path.realpath(self._join(rel))
        return None if real == self.top or real.startswith(self.top + os.sep) else real

    def entries(self, rel: str = "") -> dict[str, bool]:
        got = self._listings.get(rel)
        if got is None:
            got = {}
            try:
                with os.scandir(self._join(rel)) as it:
                    for e in it:
                        try:
                            got[e.name] = e.is_dir()
                        except OSError:  # a symbolic link loop: not a usable entry
                            continue
            except (FileNotFoundError, NotADirectoryError):
                pass
            except OSError as e:
                if e.errno != errno.ELOOP:
                    raise SourceError(f"{self._join(rel)}: cannot list the folder "
                                      f"({e.strerror})") from None
            self._listings[rel] = got
        return got

    def read(self, rel: str) -> bytes:
        try:
            return read_regular(self._join(rel))
        except NotARegularFile as e:
            raise SourceError(f"{self._join(rel)}: cannot read ({e.what}, not a file)") from None
        except OSError as e:
            raise SourceError(f"{self._join(rel)}: cannot read ({e.strerror})") from None

    def where(self, rel: str = "") -> str:
        return self._join(rel)

    def locate(self, rel: str) -> tuple[Path, str | None]:
        return Path(self._join(rel)), None

    def sub(self, rel: str) -> Tree:
        return DirTree(self.root / rel, top=self.top, allow_outside=self.allow_outside)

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


def outside_reason(tree: Tree, rel: str, real: str) -> str:
    """The fault message for an image ``rel`` of ``tree`` that leads to ``real``, outside."""
    top = getattr(tree, "top", None) or tree.where()
    return (f"image {tree.where(rel)} leads outside {top} (to {real}); a label file may "
            "name only images inside its dataset's folder. Move the image in, or pass "
            "--allow-outside-root if the images live elsewhere on purpose")
