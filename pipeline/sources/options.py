"""What a user can tell a dataset reader (``msapr pack`` passes its options through)."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

from msapr.config.choices import Convention, OnError, Position, QuatOrder, check
from msapr.manifests.schema import is_field_of_view
from msapr.pipeline.sources.errors import SourceError


@dataclass
class SourceOptions:
    """Options of :func:`msapr.pipeline.sources.load_source`; each says which format uses it."""

    format: str | None = None  # a registered format; None: detect from the files
    name: str | None = None  # dataset name; default: the dataset root folder's name
    root: Path | None = None  # csv/table: the folder img_path is relative to (default: its own)
    # csv/table: which rotation the quaternions are. csv: required (the reference
    # implementation's files do not say); table: default c2w, the project convention.
    convention: Convention | None = None
    # table: the x, y, z columns are the camera centre, or the translation t of the
    # world-to-camera transform X_cam = R_w2c X_world + t (COLMAP's tvec).
    position: Position = "centre"
    quat_order: QuatOrder = "wxyz"  # table: order of the q1..q4 columns
    columns: dict[str, str] = field(default_factory=dict)  # table: logical -> actual name
    test_every: int = 0  # colmap: image i (0-based, sorted by name) is test when i % k == 0
    train_list: Path | None = None  # colmap: files listing image names per split
    test_list: Path | None = None
    images: Path | None = None  # colmap: the image folder (default: found beside the model)
    scenes: list[str] = field(default_factory=list)  # read only these scenes (empty: all)
    # 7scenes, cambridge, csv, table: read the poses alone; the images need not exist (what
    # `msapr synth --trajectory` renders along). Records then point at absent files.
    poses_only: bool = False
    # csv, table: refuse a file of more rows than this before holding them (0: no limit;
    # `msapr synth --trajectory` sets one, since each pose becomes an image to render).
    max_rows: int = 0
    on_error: OnError = "fail"
    # Every reader keeps the images it packs inside its dataset's folder (resolved, symlinks
    # included): a label line naming ../x.png, /etc/x.png or a symlink that leads out is a
    # bad sample, so a label file cannot pull any image of the host into a pack. True: the
    # user knows the images live elsewhere (`msapr pack --allow-outside-root`).
    allow_outside: bool = False
    # Every image's horizontal field of view in degrees, recorded in the manifests in place
    # of what the reader found (`msapr pack --hfov`): for datasets whose files do not say it
    # (Cambridge, csv, a table without an hfov column) or say it wrongly. None: the
    # reader's (or none).
    hfov_deg: float | None = None

    def __post_init__(self) -> None:
        if self.convention is not None:
            check(Convention, self.convention, "--convention", SourceError)
        check(Position, self.position, "--position", SourceError)
        check(QuatOrder, self.quat_order, "--quat-order", SourceError)
        check(OnError, self.on_error, "--on-error", SourceError)
        if self.hfov_deg is not None and not is_field_of_view(self.hfov_deg):
            raise SourceError(f"--hfov: {self.hfov_deg} must be a field of view in degrees, "
                              "in (0, 180): the image's width as an angle seen from the camera")
        if self.test_every < 0:
            raise SourceError(f"--test-every: {self.test_every} must be >= 1 (or 0: not used)")
