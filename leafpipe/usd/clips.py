"""A cache's clip folder: the chunk layers' names, what a layer holds, which layer gives each frame,
and the clean-up of layers that newer ones replace.

Names: ``clips/<shot>.leaves.<first>-<last><suffix>`` (frames zero-padded to four digits), so two
chunkings of a shot never share a name; two tasks of the same frames write the same name, each
atomically (a rewrite replaces the layer whole). Layers named ``<shot>.leaves.<first><suffix>`` (by
their first frame only, as earlier leafpipe versions wrote them) are read too.

A layer is read by :func:`read_clip` from the file as it is now (never a copy this process has
open); a damaged file (truncated, garbage: pxr raises) gives a :class:`ClipInfo` with the reason,
never an exception. It is *complete* for a shot (:func:`unusable` is None) when it is a leafpipe
clip layer of the shot's config hash and leaf count, holds exactly the frames its name says, and
has a leaf sample at each of them.

Of two layers the *newer* is the one written later (file modification time; equal times: the
later name), so the order of two versions of layers never changes once they are written.
For each frame the stitch takes the newest complete layer that holds it (:func:`choose`), and
a Cache task removes a layer only when every frame of it is held by a newer complete layer
(:func:`retire_covered`). The newest holder of a frame is therefore never removed, whatever
tasks run at the same time: no order or overlap of Cache tasks loses a frame.
"""

from __future__ import annotations

import contextlib
import dataclasses
import os
import re
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from typing import Any
from pathlib import Path

from pxr import Sdf, Tf

from leafpipe.atomic import temp_name
from leafpipe.frames import format_frame_spec
from leafpipe.usd.layers import LEAVES_PATH, check_suffix, pxr_reason


@dataclass(frozen=True)
class ClipInfo:
    """One chunk layer on disk: the frames it holds, what it was written for, how new it is."""

    path: Path
    start: int
    end: int
    config_hash: str | None = None
    leaf_count: int | None = None
    sample_frames: frozenset[int] = frozenset()   # frames with a leaf positions sample
    problem: str | None = None                   # unreadable or not a clip layer (start/end: its name's)
    version: tuple[int, str] = (0, "")           # (mtime ns, name): the newer layer compares greater
    identity: tuple[int, int, int] = (0, 0, 0)   # (device, inode, mtime ns) of the file that was read
    layer: Any = field(default=None, compare=False, repr=False)      # the Sdf.Layer read (when kept)

    @property
    def damaged(self) -> bool:
        return self.problem is not None

    def holds(self, frame: int) -> bool:
        return self.start <= frame <= self.end


@dataclass(frozen=True)
class Segment:
    """A run of the stitched frames that one chunk layer gives: active from ``active`` (a stage time)
    until the next segment's."""

    clip: ClipInfo
    active: int
    frames: tuple[int, ...]


# ----------------------------------------------------------------------------- names
def clip_path(out_dir: str | os.PathLike, shot_name: str, start: int, end: int, suffix: str = ".usdc") -> Path:
    """The path of the chunk layer of frames ``start..end``: ``out_dir/clips/<shot>.leaves.####-####<suffix>``."""
    check_suffix(Path(f"x{suffix}"))
    return Path(out_dir) / "clips" / f"{shot_name}.leaves.{start:04d}-{end:04d}{suffix}"


def _pattern(shot_name: str) -> re.Pattern:
    return re.compile(rf"^{re.escape(shot_name)}\.leaves\.(-?\d+)(?:-(-?\d+))?\.usd[ac]?$")


def name_range(path: Path, shot_name: str) -> tuple[int, int | None] | None:
    """``(first, last)`` frames a chunk layer's name gives (``last`` None for a first-frame-only
    name), or None when ``path`` is no chunk layer name of the shot."""
    m = _pattern(shot_name).match(path.name)
    if not m:
        return None
    return int(m.group(1)), (int(m.group(2)) if m.group(2) is not None else None)


def clip_files(clip_dir: str | os.PathLike, shot_name: str) -> list[Path]:
    """The shot's chunk layers in ``clip_dir`` (temporary files, the manifest, other shots excluded)."""
    clip_dir = Path(clip_dir)
    if not clip_dir.is_dir():
        return []
    return sorted(p for p in clip_dir.iterdir() if name_range(p, shot_name) is not None)


# ----------------------------------------------------------------------------- reading
def _stat_key(st: os.stat_result) -> tuple[int, int, int]:
    return st.st_dev, st.st_ino, st.st_mtime_ns


def read_clip(path: Path, shot_name: str, *, keep_layer: bool = False) -> ClipInfo | None:
    """What the chunk layer at ``path`` holds, read from the file as it is now.

    Returns:
        Its :class:`ClipInfo` (``problem`` set when it is damaged or no clip layer; then its frames
        are its name's, if the name gives them), or None when the file is gone or was replaced
        while it was read (another task's clean-up or rewrite: it is not judged).
    """
    first, last = name_range(path, shot_name) or (0, None)
    try:
        st = os.stat(path)
    except FileNotFoundError:
        return None
    named = ClipInfo(path=path, start=first, end=first if last is None else last,
                     version=(st.st_mtime_ns, path.name), identity=_stat_key(st))
    try:
        layer = Sdf.Layer.OpenAsAnonymous(str(path))
        problem = None if layer is not None else "cannot be read as a USD layer"
    except Tf.ErrorException as e:
        layer, problem = None, pxr_reason(e)
    try:
        if _stat_key(os.stat(path)) != named.identity:
            return None
    except FileNotFoundError:
        return None
    if problem is None and not (layer.HasStartTimeCode() and layer.HasEndTimeCode()):
        problem = "not a leafpipe clip layer (no startTimeCode/endTimeCode)"
    if problem is not None:
        return dataclasses.replace(named, problem=problem)
    info = dict(layer.customLayerData).get("leafpipe", {})
    times = layer.ListTimeSamplesForPath(LEAVES_PATH.AppendProperty("positions"))
    return dataclasses.replace(named, start=int(layer.startTimeCode), end=int(layer.endTimeCode),
                               config_hash=info.get("configHash"), leaf_count=info.get("leafCount"),
                               sample_frames=frozenset(int(t) for t in times if float(t).is_integer()),
                               layer=layer if keep_layer else None)


def unusable(clip: ClipInfo, shot_name: str, config_hash: str, leaf_count: int | None) -> str | None:
    """Why ``clip`` cannot give frames of the shot (config ``config_hash``, ``leaf_count`` leaves;
    None: any count), or None when it is complete."""
    if clip.problem is not None:
        return f"damaged ({clip.problem})"
    if clip.config_hash != config_hash:
        return f"written for another config ({str(clip.config_hash)[:12]})"
    first, last = name_range(clip.path, shot_name) or (None, None)
    if first is not None and (first, clip.end if last is None else last) != (clip.start, clip.end):
        return f"holds frames {clip.start}:{clip.end}, not those of its name"
    if leaf_count is not None and clip.leaf_count != leaf_count:
        return f"holds {clip.leaf_count} leaves, the shot has {leaf_count}"
    lacking = [f for f in range(clip.start, clip.end + 1) if f not in clip.sample_frames]
    if lacking:
        return f"no leaf samples for frames {format_frame_spec(lacking)} of its range {clip.start}:{clip.end}"
    return None


def choose(frames: Sequence[int], complete: Iterable[ClipInfo]) -> dict[int, ClipInfo]:
    """For each frame the newest complete layer that holds it (frames no layer holds are absent)."""
    complete = sorted(complete, key=lambda c: c.version, reverse=True)
    out = {}
    for f in frames:
        holder = next((c for c in complete if c.holds(f)), None)
        if holder is not None:
            out[f] = holder
    return out


# ----------------------------------------------------------------------------- clean-up
def retire_covered(path: Path, shot_name: str, config_hash: str, leaf_count: int, *,
                   before_removal: Callable[[], None] = lambda: None,
                   on_damaged: Callable[[ClipInfo], None] = lambda c: None) -> list[Path]:
    """Remove the shot's other chunk layers beside ``path`` that overlap its frames and whose every
    frame a newer complete layer holds (layers of an earlier chunking, of another config, damaged
    ones). ``before_removal()`` runs once before the first removal (the stitched root goes first);
    ``on_damaged(clip)`` for each damaged layer met. Returns the removed paths."""
    mine = name_range(path, shot_name)
    if mine is None or mine[1] is None:
        return []
    files = clip_files(path.parent, shot_name)
    read: dict[Path, ClipInfo | None] = {}

    def info(p: Path) -> ClipInfo | None:
        if p not in read:
            read[p] = read_clip(p, shot_name)
        return read[p]

    removed: list[Path] = []
    for other in files:
        if other == path:
            continue
        old = _range_of(other, shot_name, info)
        if old is None or old[1] < mine[0] or old[0] > mine[1]:
            continue
        clip = info(other)
        if clip is None:
            continue
        if clip.damaged:
            on_damaged(clip)
        witnesses = [c for p in files if p != other and p not in removed
                     and (r := _range_of(p, shot_name, info)) is not None
                     and r[1] >= old[0] and r[0] <= old[1] and (c := info(p)) is not None
                     and c.version > clip.version and unusable(c, shot_name, config_hash, leaf_count) is None]
        if all(any(c.holds(f) for c in witnesses) for f in range(old[0], old[1] + 1)):
            if not removed:
                before_removal()
            if _remove_version(other, clip.identity):
                removed.append(other)
    return removed


def _range_of(p: Path, shot_name: str, info) -> tuple[int, int] | None:
    """A layer's frames: its name's, or (first-frame-only names) those it holds (None if unknown)."""
    first, last = name_range(p, shot_name) or (None, None)
    if first is None:
        return None
    if last is not None:
        return first, last
    clip = info(p)
    return None if clip is None or clip.damaged else (clip.start, clip.end)


def _remove_version(path: Path, identity: tuple[int, int, int]) -> bool:
    """Remove the file at ``path`` if it is still the version that was judged (``identity``): it is
    moved aside first, so a version written since (a newer layer) is put back, never removed."""
    aside = temp_name(path, os.getpid())
    try:
        os.rename(path, aside)
    except FileNotFoundError:
        return False
    judged = False
    try:
        judged = _stat_key(os.stat(aside)) == identity
    finally:
        if not judged:
            _put_back(aside, path)
        with contextlib.suppress(FileNotFoundError):
            os.unlink(aside)
    return judged


def _put_back(aside: Path, path: Path) -> None:
    """Link ``aside`` at ``path`` unless a version was written there in between."""
    try:
        os.link(aside, path)
    except FileExistsError:
        pass
    except OSError:                            # a file system without hard links
        if not path.exists():
            os.rename(aside, path)
