"""Review movies: H.264 MP4 from display images, one movie frame per shot frame, with the shot and
frame number burnt in.

Encoding is PyAV's (FFmpeg's libx264, ``yuv420p``, the shot's frame rate as the stream's exact
rational rate, so editorial sees 24 or 24000/1001 fps); text is drawn with Pillow's bundled font.
The pictures are for a Rec.709 display (the callers' :func:`leafpipe.render.outputs.preview.to_display`
with ``display="rec709"``: Rec.709 primaries, BT.1886) and say so: the stream is tagged BT.709 for
colour primaries, transfer and matrix, limited range (:data:`BT709`, in the H.264 VUI and the MP4's
``colr`` box), and the RGB pictures become Y'CbCr with the BT.709 matrix (swscale's default would be
BT.601's). A ``tmcd`` timecode track (FFmpeg's, from the stream's ``timecode`` tag) starts at the
first frame's number at the movie's rate (:func:`timecode`: frame 1001 at 24 fps is 00:00:41:17).
Odd image sizes are padded by one black row/column (4:2:0 needs even sizes). The movie is written
to a temporary name and renamed when complete (:func:`leafpipe.atomic.atomic_output`).
"""

from __future__ import annotations

from collections.abc import Iterable
from fractions import Fraction
from pathlib import Path

import numpy as np


BT709 = {"color_primaries": "BT709", "color_trc": "BT709", "colorspace": "ITU709", "color_range": "MPEG"}
"""The stream's colour tags: codec-context attribute -> the name in PyAV's enum of it."""


def nominal_rate(fps: Fraction) -> int:
    """The whole frames a timecode second counts at ``fps`` (24 at 24000/1001), rounded as FFmpeg
    rounds it (half up)."""
    fps = Fraction(fps)
    return max(1, (fps.numerator + fps.denominator // 2) // fps.denominator)


def timecode(frame: int, fps: Fraction) -> str:
    """The non-drop SMPTE timecode ``HH:MM:SS:FF`` of frame number ``frame`` counted from
    00:00:00:00 at the nominal rate of ``fps`` (wrapping at 24 hours)."""
    rate = nominal_rate(fps)
    f = int(frame) % (rate * 86400)
    seconds, ff = divmod(f, rate)
    return f"{seconds // 3600:02d}:{seconds // 60 % 60:02d}:{seconds % 60:02d}:{ff:02d}"


def _colour_tags(cc) -> None:
    """Tag the codec context ``cc`` with :data:`BT709`."""
    from av.video import reformatter as r

    enums = {"color_primaries": r.ColorPrimaries, "color_trc": r.ColorTrc, "colorspace": r.Colorspace,
             "color_range": r.ColorRange}
    for attr, name in BT709.items():
        setattr(cc, attr, enums[attr][name])


def burn_in(img: np.ndarray, text: str) -> np.ndarray:
    """``img`` (H, W, 3) uint8 with ``text`` in white on a dark box at the bottom left."""
    from PIL import Image, ImageDraw, ImageFont

    im = Image.fromarray(np.ascontiguousarray(img, np.uint8))
    draw = ImageDraw.Draw(im)
    size = max(10, img.shape[0] // 18)
    font = ImageFont.load_default(size=size)
    x0, y0, x1, y1 = draw.textbbox((0, 0), text, font=font)
    pad = max(2, size // 4)
    top = img.shape[0] - (y1 - y0) - 3 * pad
    draw.rectangle((0, top, x1 - x0 + 2 * pad, img.shape[0]), fill=(0, 0, 0))
    draw.text((pad - x0, top + pad - y0), text, fill=(255, 255, 255), font=font)
    return np.asarray(im)


def _even(img: np.ndarray) -> np.ndarray:
    h, w = img.shape[:2]
    if h % 2 == 0 and w % 2 == 0:
        return img
    out = np.zeros((h + h % 2, w + w % 2, 3), np.uint8)
    out[:h, :w] = img
    return out


class MovieWriter:
    """Append display frames (for a Rec.709 display) to an H.264 MP4, tagged BT.709, written
    atomically on :meth:`close`; its timecode track starts at ``first_frame`` (None: none).

    Use as a context manager: the file appears at ``path`` only when the block completes.
    """

    def __init__(self, path: str | Path, fps: Fraction, crf: int = 18, first_frame: int | None = None):
        from leafpipe.atomic import atomic_output

        self._ctx = atomic_output(path)
        self._fps, self._crf = Fraction(fps), int(crf)
        self._first = first_frame
        self._container = self._stream = None
        self.frames = 0

    def __enter__(self) -> MovieWriter:
        import av

        tmp = self._ctx.__enter__()
        self._container = av.open(str(tmp), mode="w", format="mp4")
        return self

    def add(self, img: np.ndarray, label: str | None = None) -> None:
        """Encode one frame (H, W, 3) uint8, with ``label`` burnt in when given."""
        import av

        img = _even(burn_in(img, label) if label else np.ascontiguousarray(img, np.uint8))
        if self._stream is None:
            self._stream = self._container.add_stream("libx264", rate=self._fps)
            if self._first is not None:          # FFmpeg writes the tmcd track from this tag
                self._stream.metadata["timecode"] = timecode(self._first, self._fps)
            cc = self._stream.codec_context
            cc.width, cc.height, cc.pix_fmt = img.shape[1], img.shape[0], "yuv420p"
            cc.options = {"crf": str(self._crf)}
            _colour_tags(cc)
        frame = self._yuv(av.VideoFrame.from_ndarray(img, format="rgb24"))
        for packet in self._stream.encode(frame):
            self._container.mux(packet)
        self.frames += 1

    @staticmethod
    def _yuv(frame):
        """Full-range RGB -> limited-range Y'CbCr 4:2:0 with the BT.709 matrix, the frame tagged so."""
        from av.video.reformatter import ColorRange, Colorspace

        return frame.reformat(format="yuv420p", src_colorspace=Colorspace.ITU709, dst_colorspace=Colorspace.ITU709,
                              src_color_range=ColorRange.JPEG, dst_color_range=ColorRange.MPEG)

    def _finish(self, complete: bool) -> None:
        """Flush the encoder (when ``complete``) and close the file."""
        try:
            if complete and self._stream is not None:
                for packet in self._stream.encode():
                    self._container.mux(packet)
        finally:
            self._container.close()
        if complete and self.frames == 0:
            raise ValueError("a movie needs at least one frame")

    def __exit__(self, exc_type, exc, tb) -> bool:
        try:
            self._finish(exc_type is None)
        except Exception as e:          # noqa: BLE001 - the movie's own failure (e.g. a full disk at the trailer)
            if exc_type is None:        # the block's error, if any, comes first
                self._ctx.__exit__(type(e), e, e.__traceback__)   # removes the temporary; one line for an OSError
                raise
        return bool(self._ctx.__exit__(exc_type, exc, tb))


def write_movie(path: str | Path, frames: Iterable[tuple[str, np.ndarray]], fps: Fraction,
                first_frame: int | None = None) -> int:
    """Encode ``(label, image)`` pairs into ``path`` (timecode from ``first_frame``); returns the
    number of frames."""
    with MovieWriter(path, fps, first_frame=first_frame) as movie:
        for label, img in frames:
            movie.add(img, label)
    return movie.frames
