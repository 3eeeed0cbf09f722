"""Write a rendered dataset as a user's capture: walks of images (or videos), no poses.

``layout="capture"``: what `msapr map` reads, with the exact poses kept aside::

    OUT/<scene>/walk-01/000000.png      one folder of frames per walk (or walk-01.mp4)
    OUT/truth.csv                       scene,image,split,x,y,z,qw,qx,qy,qz per frame:
                                        camera centre (m) and camera-to-world quaternion

``truth.csv`` is a table `msapr pack` reads (format ``table``) and `msapr map --align-to`
takes (known positions of the frames), so the rendered truth can check a map end to end.
Walks numbered after the training ones are the ones the plan calls test.
"""

from __future__ import annotations

import csv
import io
from pathlib import Path

import numpy as np
from msapr.synth.plan import ScenePlan

TRUTH_FILE = "truth.csv"
VIDEO_FPS = 10  # frames per second the videos are written at
_HEADER = ("scene", "image", "split", "x", "y", "z", "qw", "qx", "qy", "qz")


def _num(v: float) -> str:
    return f"{float(v):.16e}"


def write_video(frames, path: Path, fps: int = VIDEO_FPS) -> None:
    """Frames ((H, W, 3) uint8, even sides) as an H.264 mp4 at high quality (PyAV)."""
    import av

    buf = io.BytesIO()
    with av.open(buf, "w", format="mp4") as container:
        stream = container.add_stream("libx264", rate=fps)
        stream.pix_fmt = "yuv420p"
        stream.options = {"crf": "12", "preset": "fast"}
        for i, img in enumerate(frames):
            if i == 0:
                stream.height, stream.width = img.shape[:2]
            frame = av.VideoFrame.from_ndarray(np.ascontiguousarray(img), format="rgb24")
            for packet in stream.encode(frame):
                container.mux(packet)
        for packet in stream.encode():
            container.mux(packet)
    path.write_bytes(buf.getvalue())


def write_capture(root: Path, sc: ScenePlan, render, encode, tick, video: bool,
                  truth: list[list[str]]) -> None:
    """One scene as walk folders (or videos) under ``root/<scene>``; its truth rows appended
    to ``truth``. ``render(c2w) -> (H, W, 3) uint8``, ``encode(image) -> PNG bytes``."""
    scene_dir = root / sc.name
    scene_dir.mkdir(parents=True)
    for seq in sc.sequences:
        images = []
        for i, (stem, m) in enumerate(zip(seq.frames, seq.c2w(), strict=True)):
            img = render(m)
            name = f"{seq.folder}/{stem}.{'jpg' if video else 'png'}"
            if video:
                images.append(img)
            else:
                (scene_dir / seq.folder).mkdir(exist_ok=True)
                (scene_dir / name).write_bytes(encode(img))
            truth.append([sc.name, name, seq.split, *map(_num, seq.position[i]),
                          *map(_num, seq.orientation[i])])
            tick()
        if video:
            write_video(images, scene_dir / f"{seq.folder}.mp4")


def write_truth(root: Path, truth: list[list[str]]) -> None:
    buf = io.StringIO()
    writer = csv.writer(buf, lineterminator="\n")
    writer.writerow(_HEADER)
    writer.writerows(truth)
    (root / TRUTH_FILE).write_text(buf.getvalue())
