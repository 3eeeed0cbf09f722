"""Decoding a JPEG's window alone (msapr.manifests.jpeg_region): the very pixels of a whole
decode cut afterwards, or a refusal that sends the image to the whole decode."""

from __future__ import annotations

import io

import numpy as np
import pytest
from msapr.config.errors import MsaprError
from msapr.manifests import jpeg_region
from msapr.manifests.images import decode_image, decode_jpeg_window
from PIL import Image


def _decoder() -> jpeg_region.RegionDecoder:
    dec = jpeg_region.region_decoder()
    if dec is None:
        pytest.skip("no libjpeg-turbo 3 library here (pip install 'msapr[jpeg]')")
    return dec


def _photo(w: int, h: int, seed: int = 0) -> np.ndarray:
    """Smooth colour shading plus noise: every block and chroma sample differs."""
    rng = np.random.default_rng(seed)
    y, x = np.mgrid[0:h, 0:w]
    base = np.stack([np.sin(x / 17 + c) * np.cos(y / 11 - c) for c in range(3)], -1) * 90 + 128
    return np.clip(base + rng.normal(0, 30, base.shape), 0, 255).astype(np.uint8)


def _jpeg(img: np.ndarray, mode: str = "RGB", **save) -> bytes:
    buf = io.BytesIO()
    Image.fromarray(img).convert(mode).save(buf, "JPEG", quality=95, **save)
    return buf.getvalue()


@pytest.mark.parametrize("progressive", [False, True])
@pytest.mark.parametrize("subsampling", [0, 1, 2], ids=["444", "422", "420"])
@pytest.mark.parametrize("size", [(341, 256), (256, 341), (333, 250), (41, 35)])
def test_a_window_is_the_whole_decode_cut(size, subsampling, progressive):
    dec = _decoder()
    w, h = size
    data = _jpeg(_photo(w, h), subsampling=subsampling, progressive=progressive)
    whole = decode_image(data, "jpg")
    rng = np.random.default_rng(w * h + subsampling)
    crops = [min(224, w, h), min(w, h), 1, 17]
    for k in range(24):
        c = crops[k % len(crops)]
        top, left = int(rng.integers(0, h - c + 1)), int(rng.integers(0, w - c + 1))
        if k % 3 == 0:
            left -= left % 16  # a window starting on a block column
        got = dec.decode(data, (h, w), top, left, (c, c))
        assert got is not None, (top, left, c)
        np.testing.assert_array_equal(got, whole[top:top + c, left:left + c])
    # the corners
    for top, left in [(0, 0), (h - c, w - c), (0, w - c), (h - c, 0)]:
        got = decode_jpeg_window(data, (h, w), (top, left, c))
        np.testing.assert_array_equal(got, whole[top:top + c, left:left + c])


def test_images_it_does_not_take_are_left_to_the_whole_decode():
    dec = _decoder()
    img = _photo(64, 48)
    data = _jpeg(img)
    assert dec.decode(data, (48, 64), 0, 0, (32, 32)) is not None
    assert dec.decode(data, (48, 65), 0, 0, (32, 32)) is None  # not the manifest's size
    assert dec.decode(data, (48, 64), 20, 0, (32, 32)) is None  # past the bottom
    assert dec.decode(data, (48, 64), 0, -1, (32, 32)) is None
    assert dec.decode(_jpeg(img, "L"), (48, 64), 0, 0, (32, 32)) is None  # grey
    assert dec.decode(_jpeg(img, "CMYK"), (48, 64), 0, 0, (32, 32)) is None
    assert dec.decode(data[:len(data) // 3], (48, 64), 0, 0, (48, 48)) is None  # cut short
    assert dec.decode(b"\xff\xd8\xff not a jpeg", (48, 64), 0, 0, (32, 32)) is None
    # an image the stream shrinks first, and bytes that are not a JPEG at all
    assert decode_jpeg_window(data, (48, 64), (0, 0, 16), resize_short=24) is None
    png = io.BytesIO()
    Image.fromarray(img).save(png, "PNG")
    assert decode_jpeg_window(png.getvalue(), (48, 64), (0, 0, 16)) is None


def test_the_library_setting_names_itself_when_it_is_wrong(monkeypatch, tmp_path):
    bogus = tmp_path / "libturbojpeg.so.0"
    bogus.write_bytes(b"not a library")
    monkeypatch.setenv(jpeg_region.LIBRARY_ENV, str(bogus))
    with pytest.raises(MsaprError, match=r"MSAPR_TURBOJPEG=.*libturbojpeg.so.0: not a "
                                         r"libjpeg-turbo 3 .* or unset it"):
        jpeg_region.find_library()
    monkeypatch.delenv(jpeg_region.LIBRARY_ENV)
    found = jpeg_region.find_library()
    if found is None:
        pytest.skip("no libjpeg-turbo 3 library here (pip install 'msapr[jpeg]')")
    monkeypatch.setenv(jpeg_region.LIBRARY_ENV, found[1])
    assert jpeg_region.find_library()[1] == found[1]


def test_threads_each_decode_with_their_own_handle():
    _decoder()
    from concurrent.futures import ThreadPoolExecutor

    images = [_jpeg(_photo(96, 80, seed)) for seed in range(4)]
    wholes = [decode_image(data, "jpg") for data in images]

    def windows(k: int) -> bool:
        for r in range(50):
            top, left = (r * 7 + k) % 17, (r * 5 + k) % 33
            got = decode_jpeg_window(images[k], (80, 96), (top, left, 63))
            if not np.array_equal(got, wholes[k][top:top + 63, left:left + 63]):
                return False
        return True

    with ThreadPoolExecutor(4) as pool:
        assert all(pool.map(windows, range(4)))


def test_a_stream_stops_at_once_on_a_wrong_library_setting(monkeypatch, tmp_path):
    from msapr.config.run import DataConfig
    from msapr.pipeline.stream import SceneStream
    from stream_packs import write_pack

    pack = write_pack(tmp_path / "p", {("d", "a"): [6]}, size=lambda i: (40, 32))
    jpeg_region.library.cache_clear()  # searched again, under the setting below
    monkeypatch.setenv(jpeg_region.LIBRARY_ENV, str(tmp_path / "missing.so"))
    stream = SceneStream([pack], DataConfig(workers=2, val_fraction=0), batch_size=2,
                         image_size=24)
    with pytest.raises(MsaprError, match=r"MSAPR_TURBOJPEG=.*missing.so: not a libjpeg-turbo 3"):
        next(iter(stream.loader()))
    # data.region_decode=false never looks for the library
    off = SceneStream([pack], DataConfig(workers=0, val_fraction=0, region_decode=False),
                      batch_size=2, image_size=24)
    assert next(iter(off.loader()))["image"].shape == (2, 3, 24, 24)
