"""Writing pictures and animations to disk, atomically (the I/O half of visualization)."""

import importlib.util
import io
import os
import tempfile
from collections.abc import Iterable
from pathlib import Path
from typing import Any

import numpy as np

from .._files._atomic import atomic_write_bytes

_ANIMATION_FORMATS = (".gif", ".mp4")


def write_figure(
    fig: Any, path: str | os.PathLike, *, dpi: int | None = None, palette: bool = False
) -> Path:
    """Write a matplotlib figure to `path`, atomically.

    The picture is rendered in memory and written to a temporary file in the same
    folder, which then replaces `path` (`os.replace`): a reader never sees a partial
    file, and a failed write leaves no file behind. Missing folders are created.

    **Arguments:**

    - `fig`: a matplotlib `Figure` (what the `flowjax.viz.plot_*` functions return).
    - `path`: the file to write; the format comes from its suffix (`.png`, `.pdf`,
      `.svg`, ...).
    - `dpi`: resolution; default the figure's own.
    - `palette`: PNG only: store 256 colours in a palette instead of full RGB (files a
      third of the size or less, for documentation; smooth gradients get slight bands).

    **Returns:** `path`, as a `Path`.

    **Raises:** `ValueError` naming the path if it cannot be written (a folder that is
    not writable, say) or the format is unknown.
    """
    path = Path(path)
    if not hasattr(fig, "savefig"):
        raise ValueError(
            f"write_figure: `fig` must be a matplotlib Figure, got {type(fig).__name__}."
        )
    fmt = path.suffix.lower().lstrip(".")
    supported = fig.canvas.get_supported_filetypes()
    if fmt not in supported:
        raise ValueError(
            f"write_figure: cannot tell the format of {path} from its suffix; use one of "
            f"{', '.join('.' + k for k in sorted(supported))}."
        )
    if palette and fmt != "png":
        raise ValueError(f"write_figure: `palette=True` needs a .png path, got {path}.")
    buf = io.BytesIO()
    fig.savefig(buf, format=fmt, dpi=dpi if dpi is not None else "figure")
    data = buf.getvalue()
    if palette:
        from PIL import Image

        image = Image.open(io.BytesIO(data)).convert("RGB")
        quantized = image.quantize(256, method=Image.Quantize.MEDIANCUT, dither=Image.Dither.NONE)
        buf = io.BytesIO()
        quantized.save(buf, format="png", optimize=True)
        data = buf.getvalue()
    atomic_write_bytes(path, data)
    return path


def _frame_array(frame: Any, i: int) -> np.ndarray:
    if hasattr(frame, "canvas") and hasattr(frame, "savefig"):
        frame.canvas.draw()
        return np.asarray(frame.canvas.buffer_rgba())[..., :3].copy()
    arr = np.asarray(frame)
    if arr.ndim == 2:
        arr = np.repeat(arr[..., None], 3, axis=-1)
    if arr.ndim != 3 or arr.shape[-1] not in (3, 4):
        raise ValueError(
            f"write_animation: `frames[{i}]` must be a Figure or an image of shape (h, w), "
            f"(h, w, 3) or (h, w, 4), got shape {arr.shape}."
        )
    if np.issubdtype(arr.dtype, np.floating):
        if not np.all(np.isfinite(arr)):
            raise ValueError(f"write_animation: `frames[{i}]` holds NaN or inf.")
        arr = np.round(np.clip(arr, 0.0, 1.0) * 255.0)
    return arr[..., :3].astype(np.uint8)


def write_animation(
    frames: Iterable[Any], path: str | os.PathLike, *, fps: float = 12.0, loop: int = 0
) -> Path:
    """Write frames to an animated GIF or an MP4 video, atomically.

    GIFs need nothing beyond imageio (with Pillow). MP4 needs an imageio video plugin,
    `av` (PyAV) or `imageio-ffmpeg`; without one, asking for `.mp4` raises a
    `ValueError` that says so.

    **Arguments:**

    - `frames`: matplotlib `Figure`s, or images (`uint8` in `[0, 255]` or floats in
      `[0, 1]`) of shape `(h, w)`, `(h, w, 3)` or `(h, w, 4)`, all the same size.
    - `path`: a `.gif` or `.mp4` file.
    - `fps`: frames per second.
    - `loop`: GIF loop count (0: forever).

    **Returns:** `path`, as a `Path`.
    """
    import imageio.v3 as iio

    path = Path(path)
    ext = path.suffix.lower()
    if ext not in _ANIMATION_FORMATS:
        raise ValueError(f"write_animation: `path` must end in .gif or .mp4, got {path}.")
    if not (np.isfinite(fps) and fps > 0):
        raise ValueError(f"write_animation: `fps` must be positive, got {fps}.")
    images = [_frame_array(f, i) for i, f in enumerate(frames)]
    if not images:
        raise ValueError("write_animation: `frames` is empty.")
    shapes = {im.shape for im in images}
    if len(shapes) != 1:
        raise ValueError(
            f"write_animation: all frames must have the same size, got {sorted(shapes)}."
        )
    stack = np.stack(images)
    if ext == ".gif":
        data = iio.imwrite("<bytes>", stack, extension=".gif", duration=1000.0 / fps, loop=loop)
    elif importlib.util.find_spec("av") is not None:
        # Even sizes: the usual H.264 pixel format halves the colour resolution.
        h, w = (stack.shape[1] // 2) * 2, (stack.shape[2] // 2) * 2
        data = iio.imwrite(
            "<bytes>", stack[:, :h, :w], extension=".mp4", plugin="pyav", codec="libx264", fps=fps
        )
    elif importlib.util.find_spec("imageio_ffmpeg") is not None:
        with tempfile.TemporaryDirectory() as tmp:
            video = Path(tmp) / "video.mp4"
            iio.imwrite(video, stack, fps=fps, macro_block_size=1)
            data = video.read_bytes()
    else:
        raise ValueError(
            f"write_animation: writing {path} needs an imageio video plugin: install `av` or "
            "`imageio-ffmpeg` (for example `pip install imageio[ffmpeg]`), or write a .gif."
        )
    atomic_write_bytes(path, data)
    return path
