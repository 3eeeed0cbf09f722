"""Decoding only a window of a JPEG, through libjpeg-turbo 3's TurboJPEG API (ctypes).

A random 224 crop of a 341x256 image needs 57% of its pixels: libjpeg-turbo can skip the
inverse DCT, upsampling and colour conversion of the rest (``tj3SetCroppingRegion``), and
stops reading after the window's last row. No wheel's Python API offers that, so this module
calls the C library itself, where it finds one of version 3 or newer:

1. the file named by the environment variable ``MSAPR_TURBOJPEG`` (an error if that file is
   not such a library, since the user asked for it);
2. the copy inside the ``turbojpeg`` wheel (``pip install "msapr[jpeg]"``; its Python module
   is not imported, only its library is loaded);
3. the system's ``libturbojpeg`` (libjpeg-turbo >= 3.0: Fedora, Arch, Homebrew, conda-forge;
   Debian and Ubuntu ship 2.1, which lacks the call).

The pixels are those of a whole decode cut afterwards, exactly: the window asked of the
library is widened by one block column on each side (the chroma upsampling reads its
neighbours) and cut to the crop here; a test compares the two on every subsampling. Only
baseline and progressive YCbCr images with 4:4:4, 4:2:2 or 4:2:0 chroma are decoded this
way; anything else, or any error or warning from the library, returns None and the caller
decodes the whole image as before (which names what is wrong with a broken one).

The TurboJPEG API reports errors by return value, never by ``longjmp``, so calling it from
Python is safe; each process (each forked loader worker) and thread opens its own handle.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import functools
import glob
import os
import threading
from importlib import metadata

import numpy as np
from msapr.config.errors import MsaprError

LIBRARY_ENV = "MSAPR_TURBOJPEG"

# The TurboJPEG 3 API's constants (turbojpeg.h).
_INIT_DECOMPRESS = 1
_PARAM_STOPONWARNING = 0
_PARAM_SUBSAMP, _PARAM_WIDTH, _PARAM_HEIGHT, _PARAM_PRECISION, _PARAM_COLORSPACE = 4, 5, 6, 7, 8
_PARAM_LOSSLESS = 15
_PF_RGB = 0
_CS_YCBCR = 1
# Chroma subsampling -> the block (iMCU) size in pixels, (width, height): 4:4:4, 4:2:2, 4:2:0.
_BLOCKS = {0: (8, 8), 1: (16, 8), 2: (16, 16)}


class _Region(ctypes.Structure):
    _fields_ = [("x", ctypes.c_int), ("y", ctypes.c_int), ("w", ctypes.c_int),
                ("h", ctypes.c_int)]


def _wheel_libraries() -> list[str]:
    """The libturbojpeg copies inside an installed ``turbojpeg`` wheel."""
    try:
        dist = metadata.distribution("turbojpeg")
    except metadata.PackageNotFoundError:
        return []
    found = []
    for f in dist.files or ():  # turbojpeg.libs/*.so* (Linux), .dylibs/*.dylib, *.dll
        name = os.path.basename(str(f))
        if ("turbojpeg" in name and name.startswith(("libturbojpeg", "turbojpeg-"))
                and (".so" in name or name.endswith((".dylib", ".dll")))):
            found.append(str(dist.locate_file(f)))
    return sorted(found)


def _system_libraries() -> list[str]:
    names = [ctypes.util.find_library("turbojpeg") or ""]
    names += glob.glob("/usr/lib*/libturbojpeg.so*") + glob.glob(
        "/usr/lib/*-linux-gnu/libturbojpeg.so*") + glob.glob("/opt/homebrew/lib/libturbojpeg*")
    return [n for n in dict.fromkeys(names) if n]


def _open(path: str) -> ctypes.CDLL | None:
    """The library at ``path`` with its argument types set, or None if it is not a
    TurboJPEG 3 library."""
    try:
        lib = ctypes.CDLL(path)
    except OSError:
        return None
    if not all(hasattr(lib, f) for f in ("tj3Init", "tj3SetCroppingRegion", "tj3Decompress8")):
        return None
    handle = ctypes.c_void_p
    lib.tj3Init.restype, lib.tj3Init.argtypes = handle, [ctypes.c_int]
    lib.tj3Destroy.argtypes = [handle]
    lib.tj3Set.argtypes = [handle, ctypes.c_int, ctypes.c_int]
    lib.tj3Get.argtypes = [handle, ctypes.c_int]
    lib.tj3DecompressHeader.argtypes = [handle, ctypes.c_char_p, ctypes.c_size_t]
    lib.tj3SetCroppingRegion.argtypes = [handle, _Region]
    lib.tj3Decompress8.argtypes = [handle, ctypes.c_char_p, ctypes.c_size_t, ctypes.c_void_p,
                                   ctypes.c_int, ctypes.c_int]
    return lib


def find_library() -> tuple[ctypes.CDLL, str] | None:
    """The first TurboJPEG 3 library of the order above and its path, or None. Raises
    :class:`MsaprError` when ``MSAPR_TURBOJPEG`` names a file that is not one."""
    asked = os.environ.get(LIBRARY_ENV, "")
    if asked:
        lib = _open(asked)
        if lib is None:
            raise MsaprError(f"{LIBRARY_ENV}={asked}: not a libjpeg-turbo 3 TurboJPEG library "
                             "(libturbojpeg, version 3.0 or newer); point it at one, or unset "
                             "it and msapr looks for one itself (data.region_decode=false "
                             "decodes whole images)")
        return lib, asked
    for candidates in (_wheel_libraries, _system_libraries):  # the system's only if needed
        for path in candidates():
            lib = _open(path)
            if lib is not None:
                return lib, path
    return None


@functools.cache
def library() -> tuple[ctypes.CDLL, str] | None:
    """:func:`find_library`'s answer, searched once per process tree: a stream calls this
    before its workers fork (they inherit the answer), so a bad ``MSAPR_TURBOJPEG`` stops it
    at once and the workers search nothing."""
    return find_library()


class RegionDecoder:
    """One process's TurboJPEG handle and scratch buffer; :meth:`decode` is the call."""

    def __init__(self, lib: ctypes.CDLL, path: str):
        self.lib, self.path = lib, path
        self.handle = lib.tj3Init(_INIT_DECOMPRESS)
        if not self.handle:
            raise OSError(f"tj3Init failed in {path}")
        lib.tj3Set(self.handle, _PARAM_STOPONWARNING, 1)  # a damaged image is not cut here
        self._scratch = np.empty(0, np.uint8)

    def __del__(self):
        if getattr(self, "handle", None):
            try:
                self.lib.tj3Destroy(self.handle)
            except Exception:  # at interpreter exit the library may be gone
                pass
            self.handle = None

    def decode(self, data: bytes, size: tuple[int, int], top: int, left: int,
               crop: tuple[int, int]) -> np.ndarray | None:
        """The ``crop = (h, w)`` window at ``(top, left)`` of the JPEG ``data``, which must be
        ``size = (height, width)``: an ``(h, w, 3)`` uint8 view of this decoder's scratch
        buffer (valid until the next call), or None where this decoder does not take the
        image (the caller then decodes it whole)."""
        lib, h = self.lib, self.handle
        if not isinstance(data, bytes) or lib.tj3DecompressHeader(h, data, len(data)) != 0:
            return None
        height, width = size
        if (lib.tj3Get(h, _PARAM_WIDTH), lib.tj3Get(h, _PARAM_HEIGHT)) != (width, height):
            return None
        block = _BLOCKS.get(lib.tj3Get(h, _PARAM_SUBSAMP))
        if (block is None or lib.tj3Get(h, _PARAM_COLORSPACE) != _CS_YCBCR
                or lib.tj3Get(h, _PARAM_PRECISION) != 8 or lib.tj3Get(h, _PARAM_LOSSLESS)):
            return None
        ch, cw = crop
        if not (0 <= top and top + ch <= height and 0 <= left and left + cw <= width):
            return None
        bw, bh = block
        x0 = max(0, (left - 1) // bw * bw)  # a block column of context on each side
        x1 = min(width, left + cw + bw)
        y0 = max(0, (top - 1) // bh * bh)  # the same above and below, cheaply
        y1 = min(height, top + ch + bh)
        w, rows = x1 - x0, y1 - y0
        if self._scratch.size < rows * w * 3:
            self._scratch = np.empty(rows * w * 3, np.uint8)
        if lib.tj3SetCroppingRegion(h, _Region(x0, y0, w, rows)) != 0:
            return None
        if lib.tj3Decompress8(h, data, len(data), self._scratch.ctypes.data, w * 3,
                              _PF_RGB) != 0:
            return None
        out = self._scratch[:rows * w * 3].reshape(rows, w, 3)
        return out[top - y0:top - y0 + ch, left - x0:left - x0 + cw]


# Per process and thread (a handle and its buffer serve one caller at a time); None: no
# library found.
_decoders: dict[tuple[int, int], RegionDecoder | None] = {}


def region_decoder() -> RegionDecoder | None:
    """This thread's decoder, or None when no TurboJPEG 3 library is found."""
    key = (os.getpid(), threading.get_ident())
    if key not in _decoders:
        found = library()
        _decoders[key] = RegionDecoder(*found) if found is not None else None
    return _decoders[key]
