"""Write a rendered dataset in 7Scenes' or Cambridge Landmarks' own layout.

7Scenes (``layout="7scenes"``)::

    OUT/<scene>/TrainSplit.txt, TestSplit.txt     lines "sequence1", "sequence2", ...
    OUT/<scene>/seq-01/frame-000000.color.png     RGB image
    OUT/<scene>/seq-01/frame-000000.pose.txt      4x4 camera-to-world matrix, tab separated

Cambridge Landmarks (``layout="cambridge"``)::

    OUT/<Scene>/dataset_train.txt, dataset_test.txt
        "Visual Landmark Dataset V1", "ImageFile, Camera Position [X Y Z W P Q R]", "", then
        "seq1/frame00001.png X Y Z W P Q R": camera centre and world-to-camera quaternion
        (scalar first)
    OUT/<Scene>/seq1/frame00001.png

A user's capture (``layout="capture"``, walks of frames or videos and no poses, the truth
aside): :mod:`msapr.synth.capture`.

Numbers are written with 17 significant digits, so they parse back to the exact float64
poses the images were rendered from. PNGs carry no timestamps: same arguments, same bytes.
"""

from __future__ import annotations

import io
from pathlib import Path

import numpy as np
from msapr.console import Progress
from msapr.geometry.pose import matrix_to_quat, quat_to_matrix
from msapr.storage import atomic
from msapr.synth.capture import write_capture, write_truth
from msapr.synth.plan import DatasetPlan, Layout, ScenePlan, SynthError, plan_dataset
from msapr.synth.render import Camera, Renderer
from PIL import Image

CAMBRIDGE_HEADER = ("Visual Landmark Dataset V1", "ImageFile, Camera Position [X Y Z W P Q R]", "")
MAX_SIDE = 4096
# zlib level 1: much faster than the default 6 for slightly larger files (bench/RESULTS.md,
# "Figures behind the code's comments"); rendering is the point here, not archival size.
PNG_LEVEL = 1


def _num(v: float) -> str:
    return f"{float(v):.16e}"  # 17 significant digits: round-trips any float64


def png_bytes(img: np.ndarray) -> bytes:
    """Deterministic PNG encoding of an (H, W, 3) uint8 image (no metadata, fixed level)."""
    buf = io.BytesIO()
    Image.fromarray(img).save(buf, format="PNG", compress_level=PNG_LEVEL)
    return buf.getvalue()


def render(renderer: Renderer, sc: ScenePlan, c2w: np.ndarray) -> np.ndarray:
    """The image of pose ``c2w`` (the poses' frame), rendered in the world's own axes."""
    return renderer.render(c2w if sc.to_render is None else sc.to_render @ c2w)


def _write_7scenes(root: Path, plan: DatasetPlan, sc: ScenePlan, renderer: Renderer, tick) -> None:
    scene_dir = root / sc.name
    for split, fname in (("train", "TrainSplit.txt"), ("test", "TestSplit.txt")):
        lines = [f"sequence{s.number}\n" for s in sc.sequences if s.split == split]
        (scene_dir / fname).parent.mkdir(parents=True, exist_ok=True)
        (scene_dir / fname).write_text("".join(lines))
    for seq in sc.sequences:
        seq_dir = scene_dir / seq.folder
        seq_dir.mkdir()
        for stem, m in zip(seq.frames, seq.c2w(), strict=True):
            (seq_dir / plan.image_name(stem)).write_bytes(png_bytes(render(renderer, sc, m)))
            text = "".join("\t".join(_num(v) for v in row) + "\n" for row in m)
            (seq_dir / f"{stem}.pose.txt").write_text(text)
            tick()


def _write_cambridge(
    root: Path, plan: DatasetPlan, sc: ScenePlan, renderer: Renderer, tick
) -> None:
    scene_dir = root / sc.name
    lists: dict[str, list[str]] = {"train": [], "test": []}
    for seq in sc.sequences:
        seq_dir = scene_dir / seq.folder
        seq_dir.mkdir(parents=True)
        # Cambridge stores the world-to-camera rotation: the transpose of the camera-to-world.
        q_w2c = matrix_to_quat(np.swapaxes(quat_to_matrix(seq.orientation), -1, -2))
        for i, (stem, m) in enumerate(zip(seq.frames, seq.c2w(), strict=True)):
            name = plan.image_name(stem)
            (seq_dir / name).write_bytes(png_bytes(render(renderer, sc, m)))
            values = " ".join(_num(v) for v in (*seq.position[i], *q_w2c[i]))
            lists[seq.split].append(f"{seq.folder}/{name} {values}\n")
            tick()
    for split in ("train", "test"):
        header = "".join(line + "\n" for line in CAMBRIDGE_HEADER)
        (scene_dir / f"dataset_{split}.txt").write_text(header + "".join(lists[split]))


def write_dataset(
    out: Path,
    *,
    layout: Layout,
    scenes: int = 3,
    train_seqs: int = 2,
    test_seqs: int = 1,
    frames: int = 50,
    size: tuple[int, int] = (160, 120),
    seed: int = 0,
    look_alike: bool = False,
    progress: bool = False,
    video: bool = False,
) -> Path:
    """Render a dataset of ``scenes`` worlds into ``out`` in ``layout``; returns ``out``.

    ``out`` becomes the dataset root (scene folders directly inside it); it must not exist
    or be an empty folder. Everything is written to a hidden sibling folder first and
    renamed into place, so ``out`` never holds half a dataset. ``size`` is (width, height).
    The poses used are ``plan_dataset(...)`` with the same arguments. ``video``: layout
    ``capture`` writes each walk as an mp4 (:mod:`msapr.synth.capture`).
    """
    check_size(size)
    plan = plan_dataset(
        layout=layout,
        scenes=scenes,
        train_seqs=train_seqs,
        test_seqs=test_seqs,
        frames=frames,
        seed=seed,
        look_alike=look_alike,
    )
    return write_plan(out, plan, size=size, progress=progress, video=video)


def check_size(size) -> None:
    """``size`` is (width, height) with each side in 8..MAX_SIDE, else a SynthError."""
    if (
        not isinstance(size, tuple | list)
        or len(size) != 2
        or not all(isinstance(v, int) and 8 <= v <= MAX_SIDE for v in size)
    ):
        shown = "x".join(map(str, size)) if isinstance(size, tuple | list) else size
        raise SynthError(
            f"--size {shown}: give WIDTHxHEIGHT with each side between 8 and "
            f"{MAX_SIDE} pixels, e.g. 160x120"
        )


def write_plan(
    out: Path, plan: DatasetPlan, *, size: tuple[int, int] = (160, 120), progress: bool = False,
    video: bool = False,
) -> Path:
    """Render ``plan`` (``plan_dataset`` or ``plan_trajectory``) into ``out``, as
    :func:`write_dataset` does; returns ``out``."""
    check_size(size)
    if video and plan.layout != "capture":
        raise SynthError("--video: only the capture layout writes walks as videos")
    if video and (size[0] % 2 or size[1] % 2):
        raise SynthError(f"--size {size[0]}x{size[1]}: videos need even sides (H.264)")
    out = Path(out)
    if out.exists() and (not out.is_dir() or any(out.iterdir())):
        raise SynthError(
            f"{out} already exists and is not an empty folder: "
            "choose a new output folder or remove this one"
        )
    camera = Camera.for_size(int(size[0]), int(size[1]))
    write = _write_7scenes if plan.layout == "7scenes" else _write_cambridge
    truth: list[list[str]] = []
    with atomic.staged_dir(out) as tmp:
        with Progress(f"rendering {plan.layout}", plan.num_frames, unit="images",
                      enabled=progress) as bar:
            for sc in plan.scenes:
                bar.info = sc.name
                renderer = Renderer(sc.scene, camera)
                if plan.layout == "capture":
                    write_capture(tmp, sc, lambda m, r=renderer, sc=sc: render(r, sc, m),
                                  png_bytes, bar.advance, video, truth)
                else:
                    write(tmp, plan, sc, renderer, bar.advance)
        if plan.layout == "capture":
            write_truth(tmp, truth)
    return out
