"""A virtual X screen (Xvfb) for the app's smoke test and its README screenshots.

Xvfb writes its framebuffer to a file (``-fbdir``, XWD format), so a screenshot is what the
X server really shows, read without a screenshot tool; Open3D's own ``render_to_image`` on
a live window broke its view.
"""

from __future__ import annotations

import os
import shutil
import struct
import subprocess
import tempfile
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import numpy as np

from cgen_tool.core.errors import CgenError

XWD_HEADER_WORDS = 25


@contextmanager
def virtual_screen(width: int = 1600, height: int = 1000, display: int | None = None) -> Iterator[Path]:
    """Xvfb on a free display number, ``DISPLAY`` set to it while inside; yields the file
    that holds its framebuffer (see :func:`read_screen`)."""
    if shutil.which("Xvfb") is None:
        raise CgenError("Xvfb is not installed (Debian package xvfb)")
    number = display if display is not None else next(n for n in range(90, 200)
                                                      if not Path(f"/tmp/.X11-unix/X{n}").exists()
                                                      and not Path(f"/tmp/.X{n}-lock").exists())
    fbdir = Path(tempfile.mkdtemp(prefix="cgen-xvfb-"))
    server = subprocess.Popen(["Xvfb", f":{number}", "-screen", "0", f"{width}x{height}x24", "-fbdir", str(fbdir),
                               "-nolisten", "tcp"], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    previous = os.environ.get("DISPLAY")
    try:
        end = time.monotonic() + 10.0
        while not Path(f"/tmp/.X11-unix/X{number}").exists():
            if server.poll() is not None or time.monotonic() > end:
                raise CgenError(f"Xvfb did not start on display :{number}")
            time.sleep(0.05)
        os.environ["DISPLAY"] = f":{number}"
        yield fbdir / "Xvfb_screen0"
    finally:
        if previous is None:
            os.environ.pop("DISPLAY", None)
        else:
            os.environ["DISPLAY"] = previous
        server.terminate()
        server.wait(10)
        shutil.rmtree(fbdir, ignore_errors=True)


def read_screen(path: Path, box: tuple[int, int, int, int] | None = None) -> np.ndarray:
    """``[H, W, 3]`` uint8 of the screen (or of ``box`` = x, y, width, height) from Xvfb's
    framebuffer file."""
    data = path.read_bytes()
    words = struct.unpack(">25I", data[:4 * XWD_HEADER_WORDS])
    header, width, height, byte_order, bits, line, colours = (words[0], words[4], words[5], words[7], words[11],
                                                              words[12], words[19])
    if bits != 32:
        raise CgenError(f"{path}: a {bits}-bit screen; start Xvfb at depth 24")
    pixels = np.frombuffer(data, np.uint8, count=line * height, offset=header + 12 * colours)
    pixels = pixels.reshape(height, line)[:, :4 * width].reshape(height, width, 4)
    rgb = pixels[..., [2, 1, 0]] if byte_order == 0 else pixels[..., [1, 2, 3]]
    if box is not None:
        x, y, w, h = box
        rgb = rgb[y:y + h, x:x + w]
    return np.ascontiguousarray(rgb)
