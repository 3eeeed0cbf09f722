"""`msapr pack`: native datasets -> webdataset shards, Parquet manifests and scene registry."""

from __future__ import annotations

import re
from pathlib import Path

import typer
from msapr.cli.choices import Convention, ImageFormat, OnError, Position, QuatOrder, completer
from msapr.cli.storage import parse_storage_options, storage_option
from msapr.config.errors import MsaprError
from msapr.pipeline.sources.options import SourceOptions
from msapr.pipeline.sources.registry import FORMATS, formats_using

_UNITS = {"": 1, "k": 1 << 10, "m": 1 << 20, "g": 1 << 30}


def _for(option: str) -> str:
    """``"csv/table: "``: the formats whose reader reads ``option`` (from the registry)."""
    return "/".join(formats_using(option)) + ": "


def parse_bytes(text: str) -> int:
    """``"64M"`` -> 67108864; plain numbers are bytes; K, M, G are powers of 1024."""
    m = re.fullmatch(r"\s*(\d+(?:\.\d+)?)\s*([kKmMgG]?)i?[bB]?\s*", text)
    if m is None or float(m.group(1)) <= 0:
        raise MsaprError(f"--shard-bytes {text!r}: give a size such as 200M, 1G or 50000000")
    return int(float(m.group(1)) * _UNITS[m.group(2).lower()])


def parse_columns(items: list[str]) -> dict[str, str]:
    out = {}
    for item in items:
        logical, sep, actual = item.partition("=")
        if not sep or not logical or not actual:
            raise MsaprError(f"--column {item!r}: write LOGICAL=ACTUAL, e.g. image=file_name")
        out[logical.strip()] = actual.strip()
    return out


def id_ranges(ids: list[int]) -> str:
    """``[0, 1, 2, 5]`` -> ``"0-2,5"``."""
    runs: list[list[int]] = []
    for i in ids:
        if runs and i == runs[-1][1] + 1:
            runs[-1][1] = i
        else:
            runs.append([i, i])
    return ",".join(str(a) if a == b else f"{a}-{b}" for a, b in runs)


def command(
    sources: list[str] = typer.Argument(
        ...,
        metavar="SOURCE",
        help="A dataset root (7Scenes, Cambridge: folders or their official zips), a single "
        "scene folder or zip (needs --name), a labels file or COLMAP model, or FORMAT:PATH to "
        f"force the format ({', '.join(FORMATS)}; docs/sources.md says what each reads).",
    ),
    out: str = typer.Option(
        ..., "--out", "-o", help="Pack directory: new, empty, or an existing pack to add to; "
        "or an object store URL (s3://bucket/pack, gs://, az://): packed in --stage, then "
        "uploaded (shards first, the registry last; a rerun uploads only what changed)."
    ),
    stage: Path = typer.Option(
        None, help="With a URL --out: the local folder the pack is built in (default: one "
        "per URL under ~/.cache/msapr/stage), kept so that reruns reuse its shards."
    ),
    check_remote: bool = typer.Option(
        False, "--check-remote", help="With a URL --out: read and hash every shard the "
        "bucket's manifests name, and upload again one whose bytes are not the shard index's "
        "(changed or damaged in the bucket). Without it a shard counts as uploaded when its "
        "object has the recorded size."),
    storage_option: list[str] = storage_option(),
    name: str = typer.Option(
        None, help="Dataset name (default: the root folder's name). One SOURCE only."
    ),
    fmt: str = typer.Option(
        None, "--format", autocompletion=completer(FORMATS),
        help=f"Force the format of every SOURCE: {', '.join(FORMATS)}."),
    root: Path = typer.Option(
        None, help=_for("root") + "the folder image paths are relative to."),
    convention: Convention = typer.Option(
        None, help=_for("convention") + "the quaternions are c2w (camera-to-world) or w2c. "
        "Required for csv."
    ),
    position: Position = typer.Option(
        Position("centre"), help=_for("position") + "x,y,z are the camera centre, or the w2c "
        "translation t."
    ),
    quat_order: QuatOrder = typer.Option(
        QuatOrder("wxyz"), help=_for("quat_order") + "order of the quaternion columns."
    ),
    column: list[str] = typer.Option(
        [], "--column", metavar="LOGICAL=ACTUAL", help=_for("columns") + "read a logical "
        "column (image, scene, split, seq, frame, x, y, z, q1..q4, hfov) from another column. "
        "Repeatable."
    ),
    test_every: int = typer.Option(
        0, help=_for("test_every") + "every K-th image (by name) is test."),
    train_list: Path = typer.Option(
        None, help=_for("train_list") + "file listing the training images."),
    test_list: Path = typer.Option(
        None, help=_for("test_list") + "file listing the test images."),
    images: Path = typer.Option(None, help=_for("images") + "the image folder."),
    hfov: float = typer.Option(
        None, "--hfov", metavar="DEG", help="Every image's horizontal field of view in "
        "degrees, recorded in the manifests (pose-consistent crops, augment.crop_turn_fov, use "
        "it). Default: what the dataset's files say (7Scenes: 57.4, COLMAP: its cameras, "
        "table: its hfov column; Cambridge, csv: unknown)."),
    scenes: list[str] = typer.Option(
        [], "--scenes", help="Pack only these scenes (comma-separated or repeated; "
        + _for("scenes").rstrip(": ") + ")."
    ),
    resize_short: int = typer.Option(
        256, min=0, help="Shorter side of stored images in pixels (the paper's training "
        "resize); never upscales; 0 keeps the originals' size."
    ),
    image_format: ImageFormat = typer.Option(ImageFormat("jpg"), help="Stored image format."),
    quality: int = typer.Option(95, min=1, max=100, help="JPEG/WebP quality (PNG ignores it)."),
    shard_samples: int = typer.Option(
        500, min=1, help="Most samples per shard; a scene's shards hold balanced counts."
    ),
    shard_bytes: str = typer.Option(
        None, help="Also cap shards at about this size (e.g. 200M), estimated from the first "
        "images of each scene."
    ),
    workers: int = typer.Option(
        None, min=0, help="Processes decoding/resizing/encoding (default: every core; 0: none)."
    ),
    on_error: OnError = typer.Option(
        OnError("fail"), help="fail: a bad sample stops the pack and nothing of the dataset is "
        "committed; skip: leave bad samples out, listed in DIR/rejects/<dataset>.parquet."
    ),
    seed: int = typer.Option(0, help="Seed of the sample order within each scene."),
    allow_outside: bool = typer.Option(
        False, "--allow-outside-root", help="Let label files name images outside the "
        "dataset's folder (../, absolute paths, symbolic links that lead out). By default "
        "such an image is a bad sample, so that a label file cannot pull any file of the "
        "machine into a pack."),
    quiet: bool = typer.Option(False, "--quiet", "-q", help="No progress or notes; only the "
                               "summary table (and errors)."),
) -> None:
    """Pack datasets into webdataset shards (one set per scene and split) with Parquet
    manifests and a scene registry whose ids stay stable as datasets are added.

    Same inputs and options give the same bytes. Rerunning after an interruption (or with
    unchanged inputs) keeps every finished shard; a second pack into the same DIR at once
    is refused. See docs/pack.md for the layout.
    """
    from msapr.console import Progress, make_console
    from msapr.pipeline.pack import PackOptions, pack
    from msapr.storage.remote import is_url

    if check_remote and not is_url(out):
        raise MsaprError(f"--check-remote checks a pack in object storage; --out {out} is a "
                         "local folder (check it with `msapr verify`)")
    if name is not None and len(sources) > 1:
        raise MsaprError("--name names one dataset: pack one SOURCE per call when using it")
    source_options = SourceOptions(
        format=fmt,
        name=name,
        root=root,
        convention=None if convention is None else convention.value,
        position=position.value,
        quat_order=quat_order.value,
        columns=parse_columns(column),
        test_every=test_every,
        train_list=train_list,
        test_list=test_list,
        images=images,
        scenes=[s.strip() for item in scenes for s in item.split(",") if s.strip()],
        on_error=on_error.value,
        allow_outside=allow_outside,
        hfov_deg=hfov,
    )
    options = PackOptions(
        resize_short=resize_short,
        image_format=image_format.value,
        quality=quality,
        shard_samples=shard_samples,
        shard_bytes=None if shard_bytes is None else parse_bytes(shard_bytes),
        workers=workers,
        on_error=on_error.value,
        seed=seed,
    )
    err = make_console(stderr=True, quiet=quiet)
    bars: dict[str, Progress] = {}

    def on_progress(dataset: str, done: int, total: int) -> None:
        if dataset not in bars:
            for bar in bars.values():
                bar.close()
            bars[dataset] = Progress(f"encoding {dataset}", total, unit="images",
                                     enabled=not quiet)
        bars[dataset].update(done, total=total)

    def log(text: str) -> None:
        err.print(text, markup=False, highlight=False)

    try:
        report = pack(out, sources, options, source_options, log=log, progress=on_progress,
                      stage=stage, storage_options=parse_storage_options(storage_option),
                      check_remote=check_remote)
    finally:
        for bar in bars.values():
            bar.close()
    _summary(report)


def _summary(report) -> None:
    from msapr.console import make_console, print_table
    from msapr.pipeline.sources.faults import renormalised_note

    header = ["dataset", "format", "train", "test", "rejects", "shards", "encoded",
              "scene ids", "time", "images/s"]
    rows = []
    for d in report.datasets:
        span = id_ranges(sorted(d.scene_ids.values()))
        rate = f"{d.encoded / d.seconds:.0f}" if d.encoded and d.seconds > 0 else "-"
        rows.append([d.dataset, d.format, str(d.samples["train"]), str(d.samples["test"]),
                     str(d.rejects), f"{d.shards} ({d.reused} kept)", str(d.encoded), span,
                     f"{d.seconds:.1f} s", rate])
    console = make_console()
    print_table(f"packed into {report.root}", header, rows, "ll" + "r" * 8, console=console)
    for d in report.datasets:
        note = renormalised_note(d.dataset, d.renormalised)
        if note is not None:
            console.print(note, markup=False, highlight=False)
