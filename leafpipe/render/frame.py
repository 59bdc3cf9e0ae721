"""The frame loop: simulate, update the leaf mesh, path trace, AOV pass, write one EXR per frame.

Built once per call of :func:`render_frames`: the leaf source (the simulation) and the Mitsuba
scene. Per frame:

1. Motion blur from sub-frame samples (Mitsuba 3.9.1 shapes ignore the shutter): ``N =
   motion_blur.samples`` offsets evenly spaced across the shutter interval, ``shutter_deg / 360``
   of a frame centred on the frame (``offset_k = ((k + 1/2) / N - 1/2) * shutter``); shutter 0 is one
   sample at offset 0. Sample k gets ``spp // N`` samples (the first ``spp % N`` one more, at least
   1), its own seed, and the images are averaged weighted by their spp, so the estimator is the
   same as one render of ``spp`` samples. The offset-0 geometry is rendered last, so the AOV pass
   (at the frame time itself) reuses its BVH when N is odd.
2. The AOV / Cryptomatte pass (:mod:`.aovpass`) at offset 0.
3. One multi-layer EXR, written atomically by :func:`leafpipe.render.exr.write_exr`.

Seeds: the sampler seed of (shot seed, frame, sub-sample) is a hash of the three, so re-rendering
a frame gives the same pixels, independent of which other frames the job renders.

Channels (EXR type): ``R G B A`` HALF (A = AOV coverage; the visible sky stays in RGB with A 0),
``Z`` FLOAT, ``N.X/Y/Z`` HALF, ``albedo.R/G/B`` HALF, ``motion.X/Y`` FLOAT, ``CryptoLeaf00..02`` and
``CryptoObject00..02`` ``.R/G/B/A`` FLOAT. Colour channels are in the shot's output space
(``outputs.exr.colour_space``, ACEScg by default), stamped in ``chromaticities``.
"""

from __future__ import annotations

import hashlib
import json
import os
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from leafpipe import __version__

STAGES = ("simulate", "geometry", "bvh_update", "render", "aov", "write")
HALF = "half"
FLOAT = "float"


def channel_types(layers) -> dict[str, str]:
    """EXR channel name -> ``"half"`` / ``"float"`` for the requested layers (RGBA always)."""
    t = {c: HALF for c in "RGBA"}
    if "depth" in layers:
        t["Z"] = FLOAT
    if "normal" in layers:
        t.update({f"N.{c}": HALF for c in "XYZ"})
    if "albedo" in layers:
        t.update({f"albedo.{c}": HALF for c in "RGB"})
    if "motion" in layers:
        t.update({f"motion.{c}": FLOAT for c in "XY"})
    for layer, typ in (("crypto_leaf", "CryptoLeaf"), ("crypto_object", "CryptoObject")):
        if layer in layers:
            t.update({f"{typ}{k:02d}.{c}": FLOAT for k in range(3) for c in "RGBA"})
    return t


def shutter_offsets(shutter_deg: float, samples: int) -> list[float]:
    """Sub-frame offsets (in frames) of the motion-blur samples, centred on the frame."""
    s = float(shutter_deg) / 360.0
    if s <= 0.0:
        return [0.0]
    n = int(samples)
    return [((k + 0.5) / n - 0.5) * s for k in range(n)]


def split_spp(spp: int, n: int) -> list[int]:
    """``spp`` split over ``n`` sub-samples (at least 1 each)."""
    base, extra = divmod(int(spp), int(n))
    return [max(1, base + (1 if k < extra else 0)) for k in range(n)]


def frame_seed(shot_seed: int, frame: int, sub, part: int = 0) -> int:
    """32-bit sampler seed of (shot seed, frame, sub-sample or pass name, render pass)."""
    key = f"{int(shot_seed)}:{int(frame)}:{sub}" + (f":{int(part)}" if part else "")
    return int.from_bytes(hashlib.blake2b(key.encode(), digest_size=4).digest(), "little")


RENDER_PASS_SAMPLES = 1 << 24   # samples per mi.render call: bounds Mitsuba's wavefront memory


def render_passes(scene, spp: int, n_pixels: int, seed_of) -> np.ndarray:
    """``mi.render`` ``spp`` samples per pixel in passes of at most RENDER_PASS_SAMPLES samples.

    Returns the SUM over passes of (image x pass spp), RGB float64 (H, W, 3); pass ``p`` uses
    ``seed_of(p)``. Splitting is fixed by the resolution, so results do not depend on anything else.
    """
    import mitsuba as mi

    per_pass = max(1, RENDER_PASS_SAMPLES // max(1, n_pixels))
    total, done, part = None, 0, 0
    while done < spp:
        s = min(per_pass, spp - done)
        img = np.asarray(mi.render(scene, spp=s, seed=seed_of(part)), np.float64)[..., :3] * s
        total = img if total is None else total + img
        done, part = done + s, part + 1
    return total


# ----------------------------------------------------------------------------- leaf sources
class LeafSource:
    """Where leaf geometry comes from. Subclasses give ``n_leaves``, ``static`` and the three methods.

    ``static``: object/dict with ``species`` (N,), ``tint`` (N, 3) linear Rec.709, optional
    ``leaf_ids``, ``faces``, ``vertex_texcoords`` (see :func:`leafpipe.render.scene.build_scene`).
    """

    n_leaves: int = 0
    static = None

    def state(self, frame: int, offset: float):
        """The simulation state at ``frame + offset``."""
        raise NotImplementedError

    def vertex_positions(self, state):
        """Flat (12N,) quad corners of ``state`` (numpy or Dr.Jit Float)."""
        raise NotImplementedError

    def displacement(self, state, frame: int, positions) -> np.ndarray | None:
        """(12N,) per-vertex displacement over one frame after ``state`` (metres), or None."""
        return None


class NoLeaves(LeafSource):
    """A shot rendered without leaves (set, ground and trunks only)."""

    def state(self, frame, offset):
        return None

    def vertex_positions(self, state):
        return np.zeros(0, np.float32)


def _np(v, cols: int | None = None) -> np.ndarray:
    a = np.asarray(v)
    if cols is not None and a.ndim == 2 and a.shape[0] == cols and a.shape[1] != cols:
        a = a.T
    return np.ascontiguousarray(a)


class SimLeafSource(LeafSource):
    """Adapter over the simulation's :class:`leafpipe.sim.LeafSim` (``state_at``, ``quads``, ``static``)."""

    def __init__(self, loaded):
        from leafpipe.sim import LeafSim

        self.sim = LeafSim(loaded.shot, base_dir=loaded.base_dir)
        self.fps = float(loaded.shot.frames.rate)
        self.frame_start = int(loaded.shot.frames.start)
        self.n_leaves = int(self.sim.n)
        st = self.sim.static_numpy()          # simulation order: the order of the quads
        q = self.sim.quads(self.sim.state_at(loaded.shot.frames.start, 0.0), normals=False)
        self.static = {"species": st["species"], "tint": st["tint"],
                       "leaf_ids": st["leaf_id"].astype(np.int64),
                       "faces": _np(q.faces).astype(np.uint32),
                       "vertex_texcoords": _np(q.vertex_texcoords).astype(np.float32)}

    def state(self, frame, offset):
        """The state at ``frame + offset``; sub-frame times before the shot start (the opening of
        the first frame's shutter) hold the start state, as nothing moves before the shot begins."""
        if frame + offset < self.frame_start:
            frame, offset = self.frame_start, 0.0
        return self.sim.state_at(frame, offset)

    def vertex_positions(self, state):
        return self.sim.quads(state, normals=False).vertex_positions

    def displacement(self, state, frame, positions):
        """Rigid motion over one frame from the state's velocity and angular velocity."""
        from leafpipe.render.aovpass import rigid_vertex_displacement

        return rigid_vertex_displacement(_np(positions), _np(state.position, 3), _np(state.velocity, 3),
                                         _np(state.angular_velocity, 3), 1.0 / self.fps)


# ----------------------------------------------------------------------------- the loop
@dataclass
class FrameReport:
    frame: int
    path: str
    seconds: dict
    clamped: dict = field(default_factory=dict)   # channel -> NaN/Inf (and half-overflow) values clamped

    def json(self) -> str:
        out = {"frame": self.frame, "path": self.path, **{k: round(v, 4) for k, v in self.seconds.items()}}
        if self.clamped:
            out["clamped"] = self.clamped
        return json.dumps(out)


class _Clock:
    def __init__(self):
        self.t = {k: 0.0 for k in STAGES}

    def add(self, stage, t0):
        self.t[stage] += time.perf_counter() - t0
        return time.perf_counter()


def output_path(loaded, out_dir: str | None) -> str:
    """The ``####`` path template: ``out_dir/<shot>.####.exr`` or ``outputs.exr.path``."""
    shot = loaded.shot
    if out_dir:
        return str(Path(out_dir) / f"{shot.name}.####.exr")
    return shot.outputs.exr.path.replace("{shot}", shot.name)


def header_for(loaded, frame: int, command_line: str) -> dict:
    from leafpipe.colour import chromaticities

    shot = loaded.shot
    return {"chromaticities": chromaticities(shot.outputs.exr.colour_space),
            "framesPerSecond": shot.frames.rate,
            "leafpipe/version": __version__, "leafpipe/shot": shot.name, "leafpipe/frame": int(frame),
            "leafpipe/seed": str(shot.seed), "leafpipe/configHash": loaded.config_hash(),
            "leafpipe/commandLine": command_line,
            "leafpipe/colourSpace": shot.outputs.exr.colour_space}


def frame_is_complete(path, config_hash: str) -> bool:
    """An EXR at ``path`` that reads back whole and whose header carries ``config_hash``."""
    if not os.path.exists(path):
        return False
    try:
        from leafpipe.render.exr import read_exr

        _, header = read_exr(path)
    except Exception:  # noqa: BLE001 - unreadable means incomplete: render it again
        return False
    return header.get("leafpipe/configHash") == config_hash


def render_frames(loaded_shot, frames, out_template: str, *, on_progress=None, leaf_source: LeafSource | None = None,
                  log_json=None, force: bool = True, command_line: str | None = None, writer=None,
                  progress: bool = True) -> list[FrameReport]:
    """Render ``frames`` of the shot to ``out_template`` (``####`` = frame number).

    Args:
        loaded_shot: a :class:`leafpipe.config.LoadedShot` (resolution, spp... already overridden).
        frames: integer frames.
        out_template: EXR path with a ``####`` run.
        on_progress: ``callback(report, done, total)`` after each frame.
        leaf_source: a :class:`LeafSource` (default: the shot's simulation).
        log_json: a text stream for one JSON line per frame (default: ``<dir>/<shot>.render.jsonl``
            beside the EXRs); ``False`` to log nowhere.
        force: re-render frames whose EXR is already complete (else those are skipped: an EXR
            counts as complete when it reads back and its header's config hash is the shot's).
        command_line: the command line stamped into the header (``leafpipe/commandLine``).
        writer: replaces :func:`leafpipe.render.exr.write_exr` (tests).
        progress: show a rich progress bar on stderr when it is a terminal.

    Returns:
        One :class:`FrameReport` per frame, with the seconds of each stage.
    """

    from leafpipe.colour import rec709_to_working
    from leafpipe.atomic import remove_stale_temps
    from leafpipe.frames import frame_path
    from leafpipe.render import cryptomatte as cm
    from leafpipe.render.aovpass import LEAF_OBJECT, LeafIds, aov_pass
    from leafpipe.render.exr import write_exr
    from leafpipe.render.scene import build_scene, check_assets, set_camera, set_leaf_positions

    shot = loaded_shot.shot
    frames = [int(f) for f in frames]
    paths = [frame_path(out_template, f) for f in frames]
    for p in paths:  # a killed earlier run of these frames may have left its temporary files
        remove_stale_temps(p)
    if not force:
        # Idempotent: frames whose EXR is complete and made from this very shot are kept.
        config_hash = loaded_shot.config_hash()
        keep = {f for f, p in zip(frames, paths) if frame_is_complete(p, config_hash)}
        paths = [p for f, p in zip(frames, paths) if f not in keep]
        frames = [f for f in frames if f not in keep]
        if not frames:
            return []
    if command_line is None:
        command_line = ""
    writer = writer or write_exr
    for d in sorted({os.path.dirname(os.path.abspath(p)) for p in paths}):
        os.makedirs(d, exist_ok=True)

    # 1. Assets first (bad files fail before any work), then the simulation and the scene, once.
    check_assets(loaded_shot)
    source = leaf_source if leaf_source is not None else SimLeafSource(loaded_shot)
    n = int(source.n_leaves)
    scene, params, info = build_scene(loaded_shot, n, source.static)
    leaf_ids = None
    if n:
        ids = (source.static or {}).get("leaf_ids") if isinstance(source.static, dict) else \
            getattr(source.static, "leaf_ids", None)
        leaf_ids = LeafIds(np.arange(n) if ids is None else np.asarray(ids))
    layers = list(shot.outputs.exr.layers)
    types = channel_types(layers)
    space = shot.outputs.exr.colour_space
    offsets = shutter_offsets(shot.render.motion_blur.shutter_deg, shot.render.motion_blur.samples)
    order = sorted(range(len(offsets)), key=lambda k: (abs(offsets[k]) < 1e-12, k))
    spps = split_spp(shot.render.spp, len(offsets))

    log_stream, log_file = None, None
    if log_json is None and frames:
        log_path = Path(paths[0]).parent / f"{shot.name}.render.jsonl"
        log_path.parent.mkdir(parents=True, exist_ok=True)
        log_file = open(log_path, "a", encoding="utf-8")
        log_stream = log_file
    elif log_json:
        log_stream = log_json

    base_header = header_for(loaded_shot, frames[0] if frames else 0, command_line)  # all but the frame is constant
    reports: list[FrameReport] = []
    bar = _progress(progress, len(frames))
    try:
        task = bar.add_task("render", total=len(frames)) if bar else None
        for done, (frame, path) in enumerate(zip(frames, paths), start=1):
            clock = _Clock()
            t = time.perf_counter()
            accum = None
            state0 = pos0 = None
            # 2. Motion-blur sub-frames (offset 0 last).
            for k in order:
                off = offsets[k]
                state = _evaluated(source.state(frame, off))
                t = clock.add("simulate", t)
                pos = _evaluated(source.vertex_positions(state))
                set_leaf_positions(params, info, pos)
                set_camera(params, info, frame + off)
                t = clock.add("geometry", t)
                params.update()
                t = clock.add("bvh_update", t)
                arr = render_passes(scene, spps[k], info.width * info.height,
                                    lambda part, k=k: frame_seed(shot.seed, frame, k, part))
                accum = arr if accum is None else accum + arr
                t = clock.add("render", t)
                if abs(off) < 1e-12:
                    state0, pos0 = state, pos
            if state0 is None:
                state0 = _evaluated(source.state(frame, 0.0))
                t = clock.add("simulate", t)
                pos0 = _evaluated(source.vertex_positions(state0))
                set_leaf_positions(params, info, pos0)
                set_camera(params, info, frame)
                t = clock.add("geometry", t)
                params.update()
                t = clock.add("bvh_update", t)
            beauty = accum / float(sum(spps))
            disp = source.displacement(state0, frame, pos0) if n else None
            t = clock.add("simulate", t)

            # 3. AOVs and Cryptomatte at the frame time.
            cam, cam_next = info.camera(frame), info.camera(frame + 1)
            aov = aov_pass(scene, info, cam, cam_next, spp=shot.render.aov_spp,
                           seed=frame_seed(shot.seed, frame, "aov"), leaf_ids=leaf_ids, vertex_displacement=disp)
            t = clock.add("aov", t)

            # 4. Channels and header; atomic write.
            rgb = rec709_to_working(beauty, space)
            ch = {"R": rgb[..., 0], "G": rgb[..., 1], "B": rgb[..., 2], "A": aov.alpha}
            if "Z" in types:
                ch["Z"] = aov.depth
            if "N.X" in types:
                for i, c in enumerate("XYZ"):
                    ch[f"N.{c}"] = aov.normal[..., i]
            if "albedo.R" in types:
                alb = rec709_to_working(aov.albedo.astype(np.float64), space)
                for i, c in enumerate("RGB"):
                    ch[f"albedo.{c}"] = alb[..., i]
            if "motion.X" in types:
                ch["motion.X"], ch["motion.Y"] = aov.motion[..., 0], aov.motion[..., 1]
            header = dict(base_header, **{"leafpipe/frame": int(frame)})
            for typ, ranked, names, ids in (("CryptoLeaf", aov.crypto_leaf, aov.leaf_names, aov.leaf_float_ids),
                                            ("CryptoObject", aov.crypto_object,
                                             [o.name for o in info.objects] + ([LEAF_OBJECT] if n else []), None)):
                if f"{typ}00.R" not in types:
                    continue
                ch.update(cm.layer_channels(typ, ranked, info.width, info.height))
                header.update(cm.metadata(typ, cm.manifest(names, ids)))
            stats = writer(path, ch, half_channels={c for c, v in types.items() if v == HALF},
                           compression=shot.outputs.exr.compression, header=header,
                           world_to_camera=cam.world_to_camera(), world_to_ndc=cam.world_to_ndc())
            clock.add("write", t)

            clamped = {}
            for counts in (getattr(stats, "nonfinite", None) or {}, getattr(stats, "half_overflow", None) or {}):
                for c, k in counts.items():
                    clamped[c] = clamped.get(c, 0) + int(k)
            if clamped:
                print(f"leafpipe: warning: frame {frame}: clamped {sum(clamped.values())} non-finite or "
                      f"out-of-range values ({', '.join(f'{c}: {k}' for c, k in sorted(clamped.items()))})",
                      file=sys.stderr)
            rep = FrameReport(frame, path, clock.t, clamped)
            reports.append(rep)
            if log_stream is not None:
                log_stream.write(rep.json() + "\n")
                log_stream.flush()
            if bar:
                bar.update(task, advance=1)
            if on_progress:
                on_progress(rep, done, len(frames))
    finally:
        if bar:
            bar.stop()
        if log_file:
            log_file.close()
    return reports


def _evaluated(x):
    """Force Dr.Jit to compute ``x`` now, so each stage's time is its own (lazy arrays otherwise
    run inside the next stage)."""
    if x is not None and not isinstance(x, (np.ndarray, float, int)):
        import drjit as dr

        dr.eval(x)
    return x


def _progress(enabled: bool, total: int):
    if not enabled or not sys.stderr.isatty() or total == 0:
        return None
    from rich.console import Console
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn, \
        TimeRemainingColumn

    bar = Progress(TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(),
                   TextColumn("ETA"), TimeRemainingColumn(), console=Console(stderr=True), transient=False)
    bar.start()
    return bar
