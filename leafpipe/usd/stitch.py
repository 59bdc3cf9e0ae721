"""The shot's root layer over its chunk layers: finding and checking the clips (:func:`find_clips`),
the value-clip metadata and manifest, and the stamp of what was stitched (:func:`record_clips`). The
rest of the root (prototypes, looks, camera, ground, set, lights) is authored by :mod:`.root`.
"""

from __future__ import annotations

import dataclasses
import hashlib
import os
import re
from collections.abc import Sequence
from fractions import Fraction
from pathlib import Path

from pxr import Gf, Sdf, Usd, Vt

from leafpipe.errors import InputError
from leafpipe.frames import format_frame_spec
from leafpipe.usd.layers import (LEAVES_PATH, CacheMeta, ClipInfo, InstancerStatic, anchored, check_static,
                                 check_suffix, open_layer, write_layer)
from leafpipe.usd.root import fill_root

ROOT_FORMATS = ("usdc", "usda")


# ------------------------------------------------------------------------------------------------
# Public API
# ------------------------------------------------------------------------------------------------

def stitch(out_dir: str | os.PathLike, meta: CacheMeta, static: InstancerStatic,
           root_format: str = "usdc", frames: Sequence[int] | None = None) -> Path:
    """Stitch ``out_dir/clips/<shot>.leaves.*`` into the root ``out_dir/<shot>.<root_format>``,
    covering exactly ``frames`` (default: the whole shot).

    Raises:
        InputError: unknown ``root_format`` (lists the known ones), or any chunk problem
            reported by :func:`find_clips` (a gap names the missing frames).
    """
    if root_format not in ROOT_FORMATS:
        raise InputError(f"unknown USD root format {root_format!r} "
                         f"(expected one of {', '.join(ROOT_FORMATS)})")
    out_dir = Path(out_dir)
    return write_root(out_dir / f"{meta.shot_name}.{root_format}", meta, static, out_dir / "clips", frames)


def write_root(path: str | os.PathLike, meta: CacheMeta, static: InstancerStatic,
               clip_dir: str | os.PathLike, frames: Sequence[int] | None = None) -> Path:
    """Write the shot's root layer over the chunk layers found in ``clip_dir``, atomically.

    Checks the chunks first (see :func:`find_clips`), writes ``clip_dir/<shot>.manifest.usda``,
    then the root: stage metadata, ``/World/Leaves`` (prototypes, static per-leaf data, value
    clips), ``/World/Looks``, ``/World/Camera`` (when the chunks carry one), ``/World/Ground``,
    ``/World/Set/*``, ``/World/Sun`` (when the sun has an intensity) and ``/World/Sky`` (when the
    dome has one).

    Args:
        path: root layer path; ``.usdc``/``.usd`` (binary) or ``.usda`` (text).
        meta: shot facts.
        static: per-leaf constants.
        clip_dir: folder holding ``<shot>.leaves.####.usd[ac]``.
        frames: the frames the root covers (its start/end time codes are their first and last);
            default: the whole shot.

    Returns:
        The root path.

    Raises:
        InputError: a missing, overlapping, incomplete or foreign chunk; bad set geometry; a
            zero sun direction; duplicate prototype or set names.
    """
    path = Path(path)
    check_suffix(path)
    _check_meta(meta)
    check_static(static)
    frames = _frames_of(meta, frames)
    clips = find_clips(clip_dir, meta, static, frames)
    clip_layers = [open_layer(c.path) for c in clips]
    meta = dataclasses.replace(meta, frame_start=frames[0], frame_end=frames[-1])   # the root's range

    manifest_path = Path(clip_dir) / f"{meta.shot_name}.manifest.usda"
    manifest = Usd.ClipsAPI.GenerateClipManifestFromLayers(clip_layers, LEAVES_PATH)
    write_layer(manifest_path, lambda layer: layer.TransferContent(manifest), streamed=False)

    def fill(layer: Sdf.Layer) -> None:
        fill_root(layer, meta, static, clips, clip_layers, path.parent)
        record_clips(layer, path.parent, clips)
        # Clip metadata last, through Sdf: a live stage over the (anonymous) layer would try to
        # open the clips relative to nothing.
        _author_clips(layer, path.parent, clips, manifest_path)

    write_layer(path, fill, streamed=False)
    return path


def find_clips(clip_dir: str | os.PathLike, meta: CacheMeta,
               static: InstancerStatic | None = None, frames: Sequence[int] | None = None) -> list[ClipInfo]:
    """The shot's chunk layers in ``clip_dir`` that hold ``frames`` (default: the whole shot),
    sorted, checked to tile them exactly.

    Every frame asked for must be in exactly one chunk, every chunk must hold a ``positions`` sample
    at each of its frames and carry this shot's config hash (and leaf count when ``static`` is
    given). Chunks wholly outside the frames are not looked at.

    Raises:
        InputError: no chunks; missing frames (named as a frame spec); overlapping chunks;
            frames outside the shot; chunks of another config among those asked for (named);
            a chunk without time-code range or with missing samples.
    """
    clip_dir = Path(clip_dir)
    frames = _frames_of(meta, frames)
    pattern = re.compile(rf"^{re.escape(meta.shot_name)}\.leaves\.-?\d+\.usd[ac]?$")
    files = sorted(p for p in clip_dir.glob(f"{glob_escape(meta.shot_name)}.leaves.*")
                   if pattern.match(p.name)) if clip_dir.is_dir() else []
    if not files:
        raise InputError(f"{clip_dir}: no clip layers {meta.shot_name}.leaves.####.usd[ac] "
                         f"(expected chunks covering frames {format_frame_spec(frames)})")
    found = [_clip_header(f) for f in files]
    clips = sorted((c for c in found if c.end >= frames[0] and c.start <= frames[-1]),
                   key=lambda c: (c.start, c.end))
    _check_config(clip_dir, clips, meta)
    for c in clips:
        _check_clip(c, static)
    _check_tiling(clip_dir, clips, meta, frames)
    return clips


def record_clips(layer: Sdf.Layer, root_dir: Path, clips: list[ClipInfo]) -> None:
    """Stamp the root with what it was stitched from: each clip layer's path (relative to the
    root), frames and sha256, so a root over since-rewritten layers is recognised
    (:func:`leafpipe.usd.read.check_root`)."""
    data = dict(layer.customLayerData)
    stamp = dict(data.get("leafpipe", {}))
    stamp["clips"] = {os.path.relpath(c.path.resolve(), root_dir.resolve()):
                      {"start": c.start, "end": c.end, "sha256": file_sha256(c.path)} for c in clips}
    data["leafpipe"] = stamp
    layer.customLayerData = data


def file_sha256(path: Path) -> str:
    """sha256 of a file's bytes, read in 1 MiB blocks."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def _frames_of(meta: CacheMeta, frames: Sequence[int] | None) -> list[int]:
    out = sorted({int(f) for f in frames}) if frames else list(range(meta.frame_start, meta.frame_end + 1))
    if not out:
        raise InputError(f"shot {meta.shot_name}: no frames to stitch")
    return out


def glob_escape(text: str) -> str:
    """Escape glob metacharacters in a literal file-name part."""
    return re.sub(r"([\[\]*?])", r"[\1]", text)


# ------------------------------------------------------------------------------------------------
# Checks
# ------------------------------------------------------------------------------------------------

def _check_meta(meta: CacheMeta) -> None:
    if meta.frame_end < meta.frame_start:
        raise InputError(f"shot {meta.shot_name}: frame_end {meta.frame_end} is before "
                         f"frame_start {meta.frame_start}")
    if Fraction(meta.fps) <= 0:
        raise InputError(f"shot {meta.shot_name}: fps must be positive (got {meta.fps})")


def _clip_header(f: Path) -> ClipInfo:
    """A chunk layer's frame range and config hash (its metadata only)."""
    layer = open_layer(f)
    if not (layer.HasStartTimeCode() and layer.HasEndTimeCode()):
        raise InputError(f"{f}: not a leafpipe clip layer (no startTimeCode/endTimeCode)")
    info = dict(layer.customLayerData).get("leafpipe", {})
    return ClipInfo(f, int(layer.startTimeCode), int(layer.endTimeCode), info.get("configHash"))


def _check_config(clip_dir: Path, clips: list[ClipInfo], meta: CacheMeta) -> None:
    """Chunks of another config of the same shot among those asked for are an error naming them."""
    foreign = [c for c in clips if c.config_hash != meta.config_hash]
    if foreign:
        names = ", ".join(f"{c.path.name} ({c.start}:{c.end})" for c in foreign)
        raise InputError(f"{clip_dir}: clip layers of another config of shot {meta.shot_name} hold frames "
                         f"asked for: {names} (written for config {str(foreign[0].config_hash)[:12]}, the "
                         f"shot's is {meta.config_hash[:12]}); re-run `leafpipe cache` for those frames "
                         "(it replaces them) or remove them")


def _check_clip(clip: ClipInfo, static: InstancerStatic | None) -> None:
    """A chunk's leaf count and a leaf sample at each of its frames."""
    layer = open_layer(clip.path)
    info = dict(layer.customLayerData).get("leafpipe", {})
    if static is not None and info.get("leafCount") != int(static.leaf_id.shape[0]):
        raise InputError(f"{clip.path}: holds {info.get('leafCount')} leaves, the shot has "
                         f"{static.leaf_id.shape[0]}")
    times = layer.ListTimeSamplesForPath(LEAVES_PATH.AppendProperty("positions"))
    have = {int(t) for t in times if float(t).is_integer()}
    lacking = [fr for fr in range(clip.start, clip.end + 1) if fr not in have]
    if lacking:
        raise InputError(f"{clip.path}: no leaf samples for frames {format_frame_spec(lacking)} "
                         f"of its range {clip.start}:{clip.end}")


def _check_tiling(clip_dir: Path, clips: list[ClipInfo], meta: CacheMeta, frames: list[int]) -> None:
    """The sorted ``clips`` hold every one of ``frames`` once, and nothing outside the shot."""
    shot_spec = f"{meta.frame_start}:{meta.frame_end}"
    outside = [c for c in clips if c.start < meta.frame_start or c.end > meta.frame_end]
    if outside:
        c = outside[0]
        raise InputError(f"{c.path}: frames {c.start}:{c.end} are outside the shot's range "
                         f"{shot_spec}")
    for a, b in zip(clips, clips[1:]):
        if b.start <= a.end:
            both = format_frame_spec(list(range(b.start, min(a.end, b.end) + 1)))
            raise InputError(f"overlapping clips: {a.path.name} ({a.start}:{a.end}) and "
                             f"{b.path.name} ({b.start}:{b.end}) both hold frames {both}")
    covered = {fr for c in clips for fr in range(c.start, c.end + 1)}
    missing = [fr for fr in frames if fr not in covered]
    if missing:
        raise InputError(f"{clip_dir}: missing clips for frames {format_frame_spec(missing)} of "
                         f"shot {meta.shot_name} (stitching {format_frame_spec(frames)}); found "
                         f"{', '.join(f'{c.start}:{c.end}' for c in clips) or 'none there'}")


# ------------------------------------------------------------------------------------------------
# Clip metadata
# ------------------------------------------------------------------------------------------------

def _author_clips(layer: Sdf.Layer, root_dir: Path, clips: list[ClipInfo],
                  manifest_path: Path) -> None:
    """Clip set ``default`` on /World/Leaves: one clip per chunk, active from its first frame,
    identity time mapping, explicit manifest (the same fields ``Usd.ClipsAPI`` writes)."""
    def rel(p: Path) -> str:
        return anchored(os.path.relpath(p.resolve(), root_dir.resolve()))

    knots = sorted({float(t) for c in clips for t in (c.start, c.end)})
    clip_set = {
        "assetPaths": Sdf.AssetPathArray([Sdf.AssetPath(rel(c.path)) for c in clips]),
        "primPath": str(LEAVES_PATH),
        "active": Vt.Vec2dArray([Gf.Vec2d(c.start, i) for i, c in enumerate(clips)]),
        "times": Vt.Vec2dArray([Gf.Vec2d(t, t) for t in knots]),
        "manifestAssetPath": Sdf.AssetPath(rel(manifest_path)),
        "interpolateMissingClipValues": False,
    }
    layer.GetPrimAtPath(LEAVES_PATH).SetInfo("clips", {"default": clip_set})
