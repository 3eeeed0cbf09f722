"""The ``on_error`` policy for bad samples: fail at the first one, or record it and go on."""

from __future__ import annotations

from collections import Counter

from msapr.config.choices import OnError, check
from msapr.pipeline.sources.base import Reject
from msapr.pipeline.sources.errors import SourceError

SKIP_HINT = "fix the file, or pass --on-error skip to leave such samples out"


def renormalised_note(dataset: str, renormalised: dict[tuple[str, str], int]) -> str | None:
    """The line that says which label quaternions a reader normalised (``renormalised``:
    counts per ``(scene, split)``, a result's), None when it normalised none: `pack` and
    `synth --trajectory` print the same."""
    if not renormalised:
        return None
    counts = ", ".join(f"{scene}/{split} {n}" for (scene, split), n
                       in sorted(renormalised.items()))
    return (f"{dataset}: {sum(renormalised.values())} label quaternions were not of unit "
            "norm (off by more than 1e-3) and were normalised: " + counts)


def at(where: str, line: int | None = None) -> str:
    """``file:line`` (the form editors and terminals link to), or just ``file``."""
    return where if line is None else f"{where}:{line}"


def earlier(first: str, now: str) -> str:
    """Name the location ``first`` briefly when it is in the same file as ``now``."""
    for sep, word in ((":", "line"), (", row ", "row")):
        head, found, tail = first.rpartition(sep)
        if found and now.startswith(head + sep) and tail.isdigit():
            return f"{word} {tail}"
    return first


class Faults:
    """Collects per-sample problems of one dataset according to its ``on_error`` policy: the
    readers' (a bad line, a missing image) and `pack`'s own (an image that does not decode,
    a duplicate frame).

    ``fail`` raises :class:`SourceError` at the first problem, its message ending in
    ``hint``; ``skip`` keeps a :class:`Reject` for each and lets the caller continue.
    Structural problems that leave nothing to skip to (a missing split file, an empty scene)
    are raised by the readers directly, whatever the policy.
    """

    def __init__(self, dataset: str, on_error: OnError, hint: str = SKIP_HINT):
        check(OnError, on_error, "--on-error", SourceError)
        self.dataset = dataset
        self.on_error = on_error
        self.hint = hint
        self.rejects: list[Reject] = []
        self.per_scene: Counter[str] = Counter()
        # Usable rows whose label quaternion had to be renormalised, per (scene, split).
        self.renormalised: Counter[tuple[str, str]] = Counter()

    def note_renormalised(self, rows, mask) -> None:
        """Count the rows (with ``scene`` and ``split``) where ``mask`` is true."""
        for row, m in zip(rows, mask, strict=True):
            if m:
                self.renormalised[(row.scene, row.split)] += 1

    def sample(self, location: str, reason: str, source: str, scene: str | None = None) -> Reject:
        """Report that the sample ``source`` (or the line at ``location``) is unusable:
        raises under ``fail``; under ``skip`` records and returns its :class:`Reject`."""
        message = f"{location}: {reason}"
        if self.on_error == "fail":
            raise SourceError(f"{message} ({self.hint})")
        reject = Reject(self.dataset, source, message)
        self.rejects.append(reject)
        if scene is not None:
            self.per_scene[scene] += 1
        return reject
