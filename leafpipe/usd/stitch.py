"""The shot's root layer over its chunk layers: the chunk layer of each frame (:func:`select_clips`:
the newest complete one, :mod:`.clips`), the value-clip metadata and manifest, and the stamp of what
was stitched (:func:`record_clips`). The rest of the root (prototypes, looks, camera, ground, set,
lights) is authored by :mod:`.root`.
"""

from __future__ import annotations

import dataclasses
import hashlib
import os
from collections.abc import Callable, Sequence
from fractions import Fraction
from pathlib import Path

from pxr import Gf, Sdf, Usd, Vt

from leafpipe.errors import InputError
from leafpipe.frames import format_frame_spec
from leafpipe.usd.clips import ClipInfo, Segment, choose, clip_files, read_clip, unusable
from leafpipe.usd.layers import (LEAVES_PATH, CacheMeta, InstancerStatic, anchored, check_static, check_suffix,
                                 write_layer)
from leafpipe.usd.root import fill_root

ROOT_FORMATS = ("usdc", "usda")


# ------------------------------------------------------------------------------------------------
# Public API
# ------------------------------------------------------------------------------------------------

def stitch(out_dir: str | os.PathLike, meta: CacheMeta, static: InstancerStatic,
           root_format: str = "usdc", frames: Sequence[int] | None = None,
           on_damaged: Callable[[ClipInfo], None] | None = None) -> Path:
    """Stitch ``out_dir/clips/<shot>.leaves.*`` into the root ``out_dir/<shot>.<root_format>``,
    covering exactly ``frames`` (default: the whole shot).

    Raises:
        InputError: unknown ``root_format`` (lists the known ones), or any chunk problem
            reported by :func:`select_clips` (a gap names the missing frames).
    """
    if root_format not in ROOT_FORMATS:
        raise InputError(f"unknown USD root format {root_format!r} "
                         f"(expected one of {', '.join(ROOT_FORMATS)})")
    out_dir = Path(out_dir)
    return write_root(out_dir / f"{meta.shot_name}.{root_format}", meta, static, out_dir / "clips", frames,
                      on_damaged)


def write_root(path: str | os.PathLike, meta: CacheMeta, static: InstancerStatic,
               clip_dir: str | os.PathLike, frames: Sequence[int] | None = None,
               on_damaged: Callable[[ClipInfo], None] | None = None) -> Path:
    """Write the shot's root layer over the chunk layers found in ``clip_dir``, atomically.

    Chooses the chunk layer of each frame first (see :func:`select_clips`), writes
    ``clip_dir/<shot>.manifest.usda``, then the root: stage metadata, ``/World/Leaves`` (prototypes, static per-leaf data, value
    clips), ``/World/Looks``, ``/World/Camera`` (when the chunks carry one), ``/World/Ground``,
    ``/World/Set/*``, ``/World/Sun`` (when the sun has an intensity) and ``/World/Sky`` (when the
    dome has one).

    Args:
        path: root layer path; ``.usdc``/``.usd`` (binary) or ``.usda`` (text).
        meta: shot facts.
        static: per-leaf constants.
        clip_dir: folder holding ``<shot>.leaves.####-####.usd[ac]``.
        frames: the frames the root covers (its start/end time codes are their first and last);
            default: the whole shot.
        on_damaged: told of each damaged chunk layer met (it gives no frames).

    Returns:
        The root path.

    Raises:
        InputError: frames no complete chunk layer holds (:func:`select_clips`); bad set geometry;
            a zero sun direction; duplicate prototype or set names.
    """
    path = Path(path)
    check_suffix(path)
    _check_meta(meta)
    check_static(static)
    frames = _frames_of(meta, frames)
    segments = select_clips(clip_dir, meta, static, frames, on_damaged)
    clips = _unique(s.clip for s in segments)
    meta = dataclasses.replace(meta, frame_start=frames[0], frame_end=frames[-1])   # the root's range

    manifest_path = Path(clip_dir) / f"{meta.shot_name}.manifest.usda"
    manifest = Usd.ClipsAPI.GenerateClipManifestFromLayers([c.layer for c in clips], LEAVES_PATH)
    write_layer(manifest_path, lambda layer: layer.TransferContent(manifest), streamed=False)

    def fill(layer: Sdf.Layer) -> None:
        fill_root(layer, meta, static, segments, path.parent)
        record_clips(layer, path.parent, clips)
        # Clip metadata last, through Sdf: a live stage over the (anonymous) layer would try to
        # open the clips relative to nothing.
        _author_clips(layer, path.parent, segments, clips, manifest_path)

    write_layer(path, fill, streamed=False)
    return path


def select_clips(clip_dir: str | os.PathLike, meta: CacheMeta, static: InstancerStatic | None = None,
                 frames: Sequence[int] | None = None,
                 on_damaged: Callable[[ClipInfo], None] | None = None) -> list[Segment]:
    """For each of ``frames`` (default: the whole shot) the newest complete chunk layer in
    ``clip_dir`` that holds it (:func:`leafpipe.usd.clips.choose`), as segments in frame order.

    Layers of another config, with another leaf count (when ``static`` is given), without a sample at
    each frame of their range, or damaged, give no frames; ``on_damaged(clip)`` is told of each
    damaged layer among those looked at when the others hold every frame. Layers wholly outside the
    frames are not looked at.

    Raises:
        InputError: no chunk layers; frames that no complete layer holds (named as a frame spec,
            with the layers that hold them but cannot give them: another config, damaged, ...).
    """
    clip_dir = Path(clip_dir)
    frames = _frames_of(meta, frames)
    files = clip_files(clip_dir, meta.shot_name)
    if not files:
        raise InputError(f"{clip_dir}: no clip layers {meta.shot_name}.leaves.####-####.usd[ac] "
                         f"(expected chunks covering frames {format_frame_spec(frames)})")
    found = [c for c in (read_clip(f, meta.shot_name, keep_layer=True) for f in files)
             if c is not None and c.end >= frames[0] and c.start <= frames[-1]]
    leaf_count = None if static is None else int(static.leaf_id.shape[0])
    why = {c.path: _unusable(c, meta, leaf_count) for c in found}
    chosen = choose(frames, [c for c in found if why[c.path] is None])
    missing = [f for f in frames if f not in chosen]
    if missing:
        _refuse_missing(clip_dir, meta, frames, missing, found, why)
    for c in found:
        if c.damaged and on_damaged is not None:
            on_damaged(c)
    return _segments(frames, chosen)


def _unusable(clip: ClipInfo, meta: CacheMeta, leaf_count: int | None) -> str | None:
    if clip.start < meta.frame_start or clip.end > meta.frame_end:
        return f"frames {clip.start}:{clip.end} are outside the shot's range {meta.frame_start}:{meta.frame_end}"
    return unusable(clip, meta.shot_name, meta.config_hash, leaf_count)


def _refuse_missing(clip_dir: Path, meta: CacheMeta, frames: list[int], missing: list[int],
                    found: list[ClipInfo], why: dict) -> None:
    """The one-line refusal of a stitch with ``missing`` frames, naming the layers that hold them
    but cannot give them."""
    holders = [c for c in found if why[c.path] is not None and any(c.holds(f) for f in missing)]
    foreign = [c for c in holders if not c.damaged and c.config_hash != meta.config_hash]
    if foreign:
        names = ", ".join(f"{c.path.name} ({c.start}:{c.end})" for c in foreign)
        raise InputError(f"{clip_dir}: clip layers of another config of shot {meta.shot_name} hold frames "
                         f"asked for: {names} (written for config {str(foreign[0].config_hash)[:12]}, the "
                         f"shot's is {meta.config_hash[:12]}); re-run `leafpipe cache` for those frames "
                         "(it replaces them) or remove them")
    usable = sorted((c for c in found if why[c.path] is None), key=lambda c: (c.start, c.end))
    bad = "".join(f"; {c.path.name}: {why[c.path]}" for c in holders)
    raise InputError(f"{clip_dir}: missing clips for frames {format_frame_spec(missing)} of "
                     f"shot {meta.shot_name} (stitching {format_frame_spec(frames)}); found "
                     f"{', '.join(f'{c.start}:{c.end}' for c in usable) or 'none there'}{bad}")


def _segments(frames: list[int], chosen: dict[int, ClipInfo]) -> list[Segment]:
    """Runs of consecutive stitched frames from one layer. The first is active from its layer's
    first frame (the shutter of the first frame opens before it), each later one from its layer's
    first frame or the frame after the previous run, whichever is later."""
    runs: list[tuple[ClipInfo, list[int]]] = []
    for f in frames:
        if runs and runs[-1][0] is chosen[f]:
            runs[-1][1].append(f)
        else:
            runs.append((chosen[f], [f]))
    out: list[Segment] = []
    for clip, fs in runs:
        active = clip.start if not out else max(clip.start, out[-1].frames[-1] + 1)
        out.append(Segment(clip, active, tuple(fs)))
    return out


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


# ------------------------------------------------------------------------------------------------
# Checks
# ------------------------------------------------------------------------------------------------

def _check_meta(meta: CacheMeta) -> None:
    if meta.frame_end < meta.frame_start:
        raise InputError(f"shot {meta.shot_name}: frame_end {meta.frame_end} is before "
                         f"frame_start {meta.frame_start}")
    if Fraction(meta.fps) <= 0:
        raise InputError(f"shot {meta.shot_name}: fps must be positive (got {meta.fps})")


# ------------------------------------------------------------------------------------------------
# Clip metadata
# ------------------------------------------------------------------------------------------------

def _unique(clips) -> list[ClipInfo]:
    """The distinct layers, in first-use order."""
    out: list[ClipInfo] = []
    for c in clips:
        if all(c is not o for o in out):
            out.append(c)
    return out


def _author_clips(layer: Sdf.Layer, root_dir: Path, segments: list[Segment], clips: list[ClipInfo],
                  manifest_path: Path) -> None:
    """Clip set ``default`` on /World/Leaves: each segment's layer active from the segment's start,
    identity time mapping, explicit manifest (the same fields ``Usd.ClipsAPI`` writes)."""
    def rel(p: Path) -> str:
        return anchored(os.path.relpath(p.resolve(), root_dir.resolve()))

    index = {id(c): i for i, c in enumerate(clips)}
    knots = sorted({float(t) for s in segments for t in (s.active, s.clip.start, s.clip.end)})
    clip_set = {
        "assetPaths": Sdf.AssetPathArray([Sdf.AssetPath(rel(c.path)) for c in clips]),
        "primPath": str(LEAVES_PATH),
        "active": Vt.Vec2dArray([Gf.Vec2d(s.active, index[id(s.clip)]) for s in segments]),
        "times": Vt.Vec2dArray([Gf.Vec2d(t, t) for t in knots]),
        "manifestAssetPath": Sdf.AssetPath(rel(manifest_path)),
        "interpolateMissingClipValues": False,
    }
    layer.GetPrimAtPath(LEAVES_PATH).SetInfo("clips", {"default": clip_set})
