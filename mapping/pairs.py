"""Which frame pairs to match: neighbours along each walk, and pairs across walks.

Along a walk, each frame is matched with the next ``overlap`` frames (consecutive frames see
the same things). Across walks every pair is matched while the capture is small
(``cross_pairs`` or fewer pairs in all); beyond that each walk is subsampled evenly, the
same stride for all, to the largest set of frames whose cross-walk pairs stay within
``cross_pairs``: the walks still join, at a cost that grows with the number of walks, not
with the square of the frames. COLMAP's vocabulary-tree retrieval needs a vocabulary file
that is not shipped; :func:`msapr.mapping.sfm.match` adds it where the user has one.
"""

from __future__ import annotations

import itertools


def _cross(walks: dict[str, list[str]], stride: int) -> set[tuple[str, str]]:
    picked = {w: names[::stride] for w, names in walks.items()}
    out: set[tuple[str, str]] = set()
    for a, b in itertools.combinations(sorted(picked), 2):
        out.update((x, y) for x in picked[a] for y in picked[b])
    return out


def cross_stride(walks: dict[str, list[str]], cross_pairs: int) -> int:
    """The smallest stride whose cross-walk pairs number at most ``cross_pairs`` (1: all);
    0 for ``cross_pairs=0`` (no pairs across walks). A budget too small for even the first
    frame of every walk keeps those first frames, so that the walks can still join."""
    if cross_pairs == 0:
        return 0
    longest = max((len(v) for v in walks.values()), default=1)
    for stride in range(1, longest + 1):
        counts = [len(v[::stride]) for v in walks.values()]
        total = sum(a * b for a, b in itertools.combinations(counts, 2))
        if total <= cross_pairs:
            return stride
    return longest


def frame_pairs(walks: dict[str, list[str]], overlap: int, cross_pairs: int
                ) -> tuple[list[tuple[str, str]], int]:
    """``(pairs, stride)``: the pairs to match (each once, in a fixed order) and the
    cross-walk stride used. ``walks``: walk -> its frame names in walk order."""
    pairs: set[tuple[str, str]] = set()
    for names in walks.values():
        for i, a in enumerate(names):
            pairs.update((a, b) for b in names[i + 1 : i + 1 + overlap])
    stride = cross_stride(walks, cross_pairs) if len(walks) > 1 else 1
    if len(walks) > 1 and stride > 0:
        pairs |= _cross(walks, stride)
    return sorted({(min(p), max(p)) for p in pairs}), stride
