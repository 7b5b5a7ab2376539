"""The rendered frames written as a video: MP4, or GIF where ffmpeg is missing.

MP4 goes through ``imageio-ffmpeg`` (its wheel ships an ffmpeg binary), GIF through Pillow
(matplotlib's own dependency) where ffmpeg is missing or a ``.gif`` is asked for.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from ..files import commit


def ffmpeg_exe() -> str | None:
    try:
        import imageio_ffmpeg
        return imageio_ffmpeg.get_ffmpeg_exe()
    except (ImportError, RuntimeError):
        return None


def write_video(path: Path, images, fps: float, size) -> Path:
    """Write the frames to ``path`` (.mp4 with ffmpeg, else .gif beside it); returns the path
    written. Written to a temporary name and renamed, so a cut run leaves no half file."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    if path.suffix.lower() == ".mp4" and ffmpeg_exe() is None:
        path = path.with_suffix(".gif")
    tmp = path.with_name(f".{path.stem}.partial{path.suffix}")
    try:
        if path.suffix.lower() == ".mp4":
            import imageio_ffmpeg
            import warnings
            w = imageio_ffmpeg.write_frames(str(tmp), tuple(size), fps=fps, codec="libx264", pix_fmt_in="rgb24",
                                            pix_fmt_out="yuv420p", quality=7, macro_block_size=8,
                                            ffmpeg_log_level="error")
            with warnings.catch_warnings():  # ffmpeg is a child process that execs at once:
                warnings.filterwarnings("ignore", "os.fork", RuntimeWarning)  # JAX's fork warning is moot
                w.send(None)
            for img in images:
                w.send(np.ascontiguousarray(img))
            w.close()
        else:
            from PIL import Image
            ims = [Image.fromarray(img).quantize(colors=128, method=Image.Quantize.MEDIANCUT) for img in images]
            ims[0].save(tmp, format="GIF", save_all=True, append_images=ims[1:], duration=round(1000 / fps), loop=0)
        commit(tmp, path)  # fsync, rename, fsync the folder
    finally:
        if tmp.exists():
            tmp.unlink()
    return path


