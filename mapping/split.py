"""Which frames of a mapped scene are test: whole walks, chosen at map time.

A test walk must be another walk than the training ones: neighbouring frames of one walk
are near-duplicates, so a test frame drawn between training frames of its own walk is
recognised, not localised, and the test error says little about a new visit. Such an
interleaved split (every K-th frame of every walk) is refused unless the user says they
know (``allow_interleaved``).
"""

from __future__ import annotations

from dataclasses import dataclass

from msapr.mapping.capture import CaptureError, CaptureScene


@dataclass(frozen=True)
class SplitRule:
    """``test_walks``: these walks (by name) are test; or ``test_every``: walks N, 2N, ...
    (1-based, in name order); or ``test_frames_every``: every K-th frame (0-based, i % K ==
    0) of every walk, only with ``allow_interleaved``."""

    test_walks: tuple[str, ...] = ()
    test_every: int = 0
    test_frames_every: int = 0
    allow_interleaved: bool = False

    def __post_init__(self) -> None:
        chosen = sum(bool(x) for x in (self.test_walks, self.test_every, self.test_frames_every))
        if chosen > 1:
            raise CaptureError("give one of --test-walk, --test-every, --test-frames-every")
        if chosen == 0:
            raise CaptureError(
                "choose the test split: --test-walk NAME (a walk the training walks cross, "
                "repeatable) or --test-every N (walks N, 2N, ... by name)")
        if self.test_every < 0 or self.test_frames_every < 0:
            raise CaptureError("--test-every / --test-frames-every: give a count >= 1")
        if self.test_frames_every and not self.allow_interleaved:
            raise CaptureError(
                f"--test-frames-every {self.test_frames_every}: test frames drawn from the "
                "training walks sit between near-identical training frames, so the test error "
                "measures recognition, not localisation; capture a separate test walk (and "
                "use --test-walk), or pass --allow-interleaved if you know this")

    def walk_splits(self, scene: CaptureScene) -> dict[str, str]:
        """Walk -> ``train``/``test``/``mixed`` (mixed: the frames decide, interleaved)."""
        names = [w.name for w in scene.walks]
        if self.test_frames_every:
            return dict.fromkeys(names, "mixed")
        if self.test_walks:
            unknown = [t for t in self.test_walks if t not in names]
            if unknown and len(unknown) == len(self.test_walks):
                raise CaptureError(f"--test-walk {unknown[0]}: scene {scene.name} has no such "
                                   f"walk (it has: {', '.join(names)})")
            test = set(self.test_walks)
        else:
            test = {n for i, n in enumerate(names, 1) if i % self.test_every == 0}
        splits = {n: "test" if n in test else "train" for n in names}
        if "train" not in splits.values() or "test" not in splits.values():
            what = "test" if "test" not in splits.values() else "training"
            raise CaptureError(
                f"scene {scene.name}: the split leaves no {what} walk (walks: "
                f"{', '.join(names)}); a scene needs one walk of each, or --test-frames-every "
                "K --allow-interleaved for a single walk")
        return splits

    def frame_split(self, walk_split: str, index: int) -> str:
        """The split of a walk's ``index``-th frame (0-based, in frame order)."""
        if walk_split != "mixed":
            return walk_split
        return "test" if index % self.test_frames_every == 0 else "train"
