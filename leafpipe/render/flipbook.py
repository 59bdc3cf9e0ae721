"""``leafpipe flipbook``: a fast motion review of a shot as an H.264 movie, before farm time is spent.

The shot renders through the normal frame loop (same simulation, camera, leaves and set) with
review settings, :data:`REVIEW_OVERRIDES` (applied before the user's ``-D``, which win): direct
lighting only (``max_depth`` 2), 2 samples per pixel, one motion-blur sample, no denoising, the
beauty layer only. Frames go straight from the renderer to the movie (no EXRs), as display images through the
preview's view transform (:func:`leafpipe.render.outputs.preview.to_display`: the shot's ``outputs.preview``
exposure and view, which the frame header carries, unless ``exposure``/``view`` are given) for a
Rec.709 display, each with the shot and frame number burnt in; the movie is tagged BT.709 and its
timecode starts at the first frame (:mod:`leafpipe.render.outputs.movie`).
"""

from __future__ import annotations

from pathlib import Path

REVIEW_OVERRIDES = ("render.max_depth=2", "render.spp=2", "render.motion_blur.samples=1", "render.denoise=false",
                    "outputs.exr.layers=[beauty]")
DEFAULT_RES = "480x270"


def flipbook(loaded, frames: list[int], out: str | Path, *, exposure: float | None = None,
             view: str | None = None, command_line: str = "", on_progress=None) -> Path:
    """Render ``frames`` of the shot (loaded with :data:`REVIEW_OVERRIDES`) into the movie ``out``
    (``on_progress``: as :func:`leafpipe.render.frame.render_frames`'; stages and frames are
    reported to :mod:`leafpipe.progress`)."""
    from leafpipe.atomic import scratch_dir
    from leafpipe.render.frame import render_frames
    from leafpipe.render.outputs.movie import MovieWriter
    from leafpipe.render.outputs.preview import to_display

    shot = loaded.shot
    # the frame loop's EXR folder (the writer sends each frame to the movie: it stays empty)
    first = int(frames[0]) if len(frames) else None
    with MovieWriter(out, shot.frames.rate, first_frame=first) as movie, scratch_dir(out) as tmp:
        def writer(path, channels, *, header, **_):
            movie.add(to_display(channels, header, exposure, view=view, display="rec709"),
                      f"{shot.name}  {header['leafpipe/frame']}")

        render_frames(loaded, frames, f"{tmp}/{shot.name}.####.exr", log_json=False, force=True,
                      command_line=command_line, writer=writer,
                      on_progress=on_progress)
    return Path(out)


def movie_from_exrs(src: str | Path, out: str | Path, *, exposure: float | None = None,
                    layer: str = "auto", view: str | None = None) -> tuple[Path, int]:
    """The same movie from a rendered EXR sequence (``leafpipe preview DIR --movie``); ``layer``,
    ``exposure`` and ``view`` as in :func:`leafpipe.render.outputs.preview.to_display` (the denoised layer
    where present; each header's preview exposure and view unless given)."""
    from fractions import Fraction

    from leafpipe.render.outputs.movie import write_movie
    from leafpipe.render.outputs.preview import frame_label, read_beauty, sequence_files, to_display

    files = sequence_files(src)
    _, first = read_beauty(files[0])
    fps = Fraction(str(first.get("framesPerSecond", 24)))
    number = frame_label(files[0], first)            # the header's frame, else the file name's

    def frames():
        for f in files:
            channels, header = read_beauty(f)
            label = f"{header.get('leafpipe/shot', f.stem)}  {header.get('leafpipe/frame', f.stem)}"
            yield label, to_display(channels, header, exposure, layer, view, display="rec709")

    return Path(out), write_movie(out, frames(), fps, first_frame=int(number) if number.lstrip("-").isdigit() else None)
