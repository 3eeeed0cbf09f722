"""What every dataset reader returns: records in the project's pose convention.

A reader parses a dataset's own files (labels, poses, split lists) and converts poses at the
edge (see :mod:`msapr.geometry.pose`). It does not decode images: packing does that in parallel
and reports unreadable images itself.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

from msapr.config.choices import Split
from msapr.pipeline.sources.archives import read_member
from msapr.storage.regular import read_regular


@dataclass(frozen=True)
class Layout:
    """What detection found: a format, the path to read, and whether it is one scene."""

    format: str
    path: Path
    single_scene: bool


@dataclass(frozen=True)
class Record:
    """One image with its pose.

    ``position``: camera centre in world coordinates (m). ``orientation``: unit quaternion
    (w, x, y, z), w >= 0, of the camera-to-world rotation. ``path`` is the file to read the
    image bytes from; when ``member`` is set, ``path`` is a zip archive and ``member`` the
    entry inside it (``"inner.zip!/entry"`` for a zip inside that zip, see
    :mod:`msapr.pipeline.sources.archives`). ``source`` is the image's path relative to the
    dataset root, as the user knows it (it maps a shard key back to the file).
    ``hfov_deg``: the image's horizontal field of view in degrees (a pinhole camera, the
    principal point at the image centre), when the dataset's files say it (7Scenes'
    documented Kinect, a COLMAP camera) or ``msapr pack --hfov`` does; None otherwise.
    """

    dataset: str
    scene: str
    split: Split
    seq: str
    frame: str
    position: tuple[float, float, float]
    orientation: tuple[float, float, float, float]
    source: str
    path: Path
    member: str | None = None
    hfov_deg: float | None = None

    def read_bytes(self) -> bytes:
        if self.member is None:
            return read_regular(self.path)
        # Archives stay open per process: reopening one per record re-parses its directory.
        return read_member(self.path, self.member)


@dataclass(frozen=True)
class Reject:
    """A sample that was skipped (``--on-error skip``), with the reason."""

    dataset: str
    source: str
    reason: str


@dataclass
class SourceResult:
    dataset: str
    format: str  # the format that was detected or forced
    root: Path
    records: list[Record] = field(default_factory=list)
    rejects: list[Reject] = field(default_factory=list)
    # Records whose label quaternion's norm was off 1 by more than print rounding (then
    # normalised), per (scene, split): shown by `pack` and `inspect`, kept in the manifests.
    renormalised: dict[tuple[str, str], int] = field(default_factory=dict)
    # A mapped capture's account of its world, kept in the manifests (`msapr map`):
    # {"units": "m" | "sfm", "scenes": {scene: {"scale_source": ..., ...}}}; empty otherwise.
    capture: dict = field(default_factory=dict)
    # What the reader noted of its input, for `pack` to show (e.g. repeated rows counted once).
    notes: list[str] = field(default_factory=list)
