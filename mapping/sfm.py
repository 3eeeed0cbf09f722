"""Structure from motion with pycolmap (COLMAP's bindings): features, matches, a model.

Every step reads and writes COLMAP's database in the scene's work folder, and COLMAP skips
what the database already holds (an image's features, a pair's matches): a killed run
restarted with the same frames redoes only what was missing. SIFT runs on the CPU; frames
are matched along and across walks (:mod:`msapr.mapping.pairs`), plus vocabulary-tree
retrieval when the user has a vocabulary file. Mapping is COLMAP's incremental mapper or
GLOMAP's global one, each ending in a global bundle adjustment with the intrinsics refined.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

from msapr.config.extras import install_hint
from msapr.mapping.capture import CaptureError
from msapr.mapping.pairs import frame_pairs
from msapr.storage.atomic import write_text

CAMERA_MODELS = ("SIMPLE_PINHOLE", "PINHOLE", "SIMPLE_RADIAL", "RADIAL", "OPENCV")
MIN_FRAMES = 3  # below this no model can be made


def pycolmap():
    try:
        import pycolmap as module
    except ImportError as e:
        raise CaptureError("msapr map needs pycolmap (COLMAP's Python bindings), which the "
                           f"map extra brings: {install_hint('map')}") from e
    return module


@dataclass(frozen=True)
class SfmSettings:
    """The structure-from-motion choices of ``msapr map`` (each is one of its options)."""

    camera_model: str = "SIMPLE_RADIAL"  # COLMAP's model of each shared camera
    single_camera: bool = False  # one camera for every walk (else one per walk)
    mapper: Literal["incremental", "global"] = "incremental"
    overlap: int = 10  # each frame matched with this many next ones of its walk
    cross_pairs: int = 3000  # the most frame pairs matched across walks
    vocab_tree: Path | None = None  # a COLMAP vocabulary file: retrieval pairs too
    max_features: int = 8192  # SIFT features per frame at most
    threads: int = 0  # 0: every usable CPU
    seed: int = 0

    def __post_init__(self) -> None:
        if self.camera_model not in CAMERA_MODELS:
            raise CaptureError(f"--camera-model {self.camera_model}: not one of "
                               f"{', '.join(CAMERA_MODELS)}")
        if self.mapper not in ("incremental", "global"):
            raise CaptureError(f"--mapper {self.mapper}: not one of incremental, global")
        if self.overlap < 1:
            raise CaptureError(f"--overlap {self.overlap}: give 1 or more frames")
        if self.cross_pairs < 0:
            raise CaptureError(f"--cross-pairs {self.cross_pairs}: give 0 or more pairs")
        if self.vocab_tree is not None and not Path(self.vocab_tree).is_file():
            raise CaptureError(f"--vocab-tree {self.vocab_tree}: no such file (a COLMAP "
                               "vocabulary tree, e.g. vocab_tree_flickr100K_words32K.bin)")

    def num_threads(self) -> int:
        if self.threads > 0:
            return self.threads
        return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else -1


def extract(db: Path, images: Path, names: list[str], s: SfmSettings) -> None:
    """SIFT features of ``names`` (paths under ``images``) into ``db``; one camera per walk
    folder (or one for all), the model ``s.camera_model``, focal length refined later."""
    pc = pycolmap()
    reader = pc.ImageReaderOptions()
    reader.camera_model = s.camera_model
    options = pc.FeatureExtractionOptions()
    options.num_threads = s.num_threads()
    options.sift.max_num_features = s.max_features
    mode = pc.CameraMode.SINGLE if s.single_camera else pc.CameraMode.PER_FOLDER
    pc.extract_features(db, images, image_names=names, camera_mode=mode,
                        reader_options=reader, extraction_options=options,
                        device=pc.Device.cpu)


def match(db: Path, work: Path, walks: dict[str, list[str]], s: SfmSettings) -> dict:
    """Match the pairs :func:`~msapr.mapping.pairs.frame_pairs` picks (and retrieval pairs
    with a vocabulary tree); returns what was matched, for the report."""
    pc = pycolmap()
    pairs, stride = frame_pairs(walks, s.overlap, s.cross_pairs)
    listing = work / "pairs.txt"
    write_text(listing, "".join(f"{a} {b}\n" for a, b in pairs))
    options = pc.FeatureMatchingOptions()
    options.num_threads = s.num_threads()
    pc.match_image_pairs(db, matching_options=options,
                         pairing_options=pc.ImportedPairingOptions(match_list_path=str(listing)),
                         device=pc.Device.cpu)
    if s.vocab_tree is not None:
        retrieval = pc.VocabTreePairingOptions()
        retrieval.vocab_tree_path = str(s.vocab_tree)
        pc.match_vocabtree(db, matching_options=options, pairing_options=retrieval,
                           device=pc.Device.cpu)
    return {"pairs": len(pairs), "cross_walk_stride": stride,
            "vocab_tree": str(s.vocab_tree) if s.vocab_tree else None}


def reconstruct(db: Path, images: Path, out: Path, s: SfmSettings) -> list:
    """The models the mapper makes, largest first (by registered frames)."""
    pc = pycolmap()
    pc.set_random_seed(s.seed)
    out.mkdir(parents=True, exist_ok=True)
    if s.mapper == "global":
        options = pc.GlobalPipelineOptions()
    else:
        options = pc.IncrementalPipelineOptions()
        options.min_model_size = MIN_FRAMES
    options.num_threads = s.num_threads()
    options.random_seed = s.seed
    if s.mapper == "global":
        models = pc.global_mapping(db, images, out, options=options)
    else:
        models = pc.incremental_mapping(db, images, out, options=options)
    return sorted(models.values(), key=lambda r: -r.num_reg_images())


def frame_reasons(db: Path, names: list[str], models: list) -> dict[str, str]:
    """Why each frame of ``names`` is not in the kept model (``models[0]``)."""
    pc = pycolmap()
    kept = {im.name for im in models[0].images.values()} if models else set()
    elsewhere = {im.name: k for k, m in enumerate(models[1:], 2) for im in m.images.values()}
    database = pc.Database.open(db)
    try:
        ids = {im.name: im.image_id for im in database.read_all_images()}
        pair_ids, geometries = database.read_two_view_geometries()
        partners: dict[int, int] = {}
        for pid, g in zip(pair_ids, geometries, strict=True):
            if len(g.inlier_matches) >= 15:
                for i in pc.pair_id_to_image_pair(pid):
                    partners[i] = partners.get(i, 0) + 1
        reasons = {}
        for name in names:
            if name in kept:
                continue
            if name in elsewhere:
                k = elsewhere[name]
                reasons[name] = (f"in model {k} of {models[k - 1].num_reg_images()} frames, "
                                 "which no match joins to the largest")
                continue
            i = ids.get(name)
            n = database.num_keypoints_for_image(i) if i is not None else 0
            if n < 50:
                reasons[name] = f"only {n} features (a plain surface, blur or darkness)"
            elif partners.get(i, 0) == 0:
                reasons[name] = f"{n} features, but matched to no other frame"
            else:
                reasons[name] = (f"matched to {partners[i]} frames, but the mapper could not "
                                 "place it (too few matches to triangulated points)")
    finally:
        database.close()
    return reasons
