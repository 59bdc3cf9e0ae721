"""The frame loop: simulate, update the leaf mesh, path trace beauty and AOVs in one pass, write one EXR.

Built once per call of :func:`render_frames`: the leaf source (the simulation) and the Mitsuba
scene with leafpipe's integrator (:mod:`.tracing.integrator`). Per frame:

1. Motion blur from sub-frame samples (Mitsuba 3.9.1 shapes ignore the shutter): ``N =
   motion_blur.samples`` offsets evenly spaced across the shutter interval, ``shutter_deg / 360``
   of a frame centred on the frame (``offset_k = ((k + 1/2) / N - 1/2) * shutter``); shutter 0 is one
   sample at offset 0. Sample k gets ``spp // N`` samples (the first ``spp % N`` one more, at least
   1), its own seeds, and the images are averaged weighted by their spp, so the estimator is the
   same as one render of ``spp`` samples.
2. Each sub-frame's samples are traced in whole-pixel tiles by the integrator, which returns the
   beauty and every AOV (Z, N, albedo, motion, the Cryptomatte IDs) of each sample from the same
   camera ray; :class:`leafpipe.render.tracing.accumulate.FrameSums` reduces them per pixel in a fixed
   order. The AOVs thus cover the shutter like the beauty (motion vectors of sub-frame k come from
   the leaves' displacement at that sub-frame).
3. The denoised beauty (:mod:`.outputs.denoise`, OIDN guided by the same samples' albedo and normal).
4. One multi-layer EXR, written atomically by :func:`leafpipe.render.outputs.exr.write_exr`.

Seeds: the sampler seed of (shot seed, frame, sub-sample, tile) is a hash of the four, so
re-rendering a frame gives the same pixels, independent of which other frames the job renders.
The ``aov`` stage of the report is now the host-side reduction of the AOV samples (no second pass).

Channels (EXR type): ``R G B A`` HALF (A = AOV coverage; the visible sky stays in RGB with A 0),
``denoised.R/G/B`` HALF (:mod:`.outputs.denoise`, when ``render.denoise``), ``Z`` FLOAT, ``N.X/Y/Z`` HALF,
``albedo.R/G/B`` HALF, ``motion.X/Y`` FLOAT, ``CryptoLeaf00..02`` and ``CryptoObject00..02``
``.R/G/B/A`` FLOAT, ``shadow.R/G/B`` HALF (with holdouts: the holdouts' direct light with the
leaves' shadows over without, 1 elsewhere; ``plate x shadow`` under the beauty ``over`` is the comp), ``spp``
FLOAT (samples traced per pixel, with ``render.adaptive``). Colour channels are in the shot's output space
(``outputs.exr.colour_space``, ACEScg by default), stamped in ``chromaticities``.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from leafpipe import __version__
from leafpipe import progress as progress_events
from leafpipe.errors import LeafpipeError
from leafpipe.render.tracing.aovs import LEAF_OBJECT, LeafIds
from leafpipe.render.tracing.leafmesh import rigid_displacement, rigid_vertex_displacement
from leafpipe.scene.camera import exposure_scale

STAGES = ("simulate", "geometry", "bvh_update", "render", "aov", "denoise", "write")
HALF = "half"
FLOAT = "float"


def channel_types(layers, denoise: bool = True, holdouts: bool = False, adaptive: bool = False) -> dict[str, str]:
    """EXR channel name -> ``"half"`` / ``"float"`` for the requested layers (RGBA always),
    ``denoised.R/G/B`` (HALF) when ``denoise`` (``render.denoise``, on by default),
    ``shadow.R/G/B`` (HALF) when the shot has ``holdouts`` and the layer is asked for, and ``spp``
    (FLOAT: the samples traced in each pixel) when ``adaptive`` (``render.adaptive``)."""
    t = {c: HALF for c in "RGBA"}
    if holdouts and "shadow" in layers:
        t.update({f"shadow.{c}": HALF for c in "RGB"})
    if denoise:
        t.update({f"denoised.{c}": HALF for c in "RGB"})
    if "depth" in layers:
        t["Z"] = FLOAT
    if "normal" in layers:
        t.update({f"N.{c}": HALF for c in "XYZ"})
    if "albedo" in layers:
        t.update({f"albedo.{c}": HALF for c in "RGB"})
    if "motion" in layers:
        t.update({f"motion.{c}": FLOAT for c in "XY"})
    if adaptive:
        t["spp"] = FLOAT
    for layer, typ in (("crypto_leaf", "CryptoLeaf"), ("crypto_object", "CryptoObject")):
        if layer in layers:
            t.update({f"{typ}{k:02d}.{c}": FLOAT for k in range(3) for c in "RGBA"})
    return t


def has_holdouts(shot) -> bool:
    """Whether the ground or a set piece is a holdout (``holdout: true``)."""
    return bool(shot.ground.holdout) or any(s.holdout for s in shot.set)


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


def render_passes(scene, spp: int, n_pixels: int, seed_of, integrator=None) -> np.ndarray:
    """``mi.render`` ``spp`` samples per pixel, one sample per pixel per call, summed on the host.

    Returns the SUM over passes of the images, RGB float64 (H, W, 3); pass ``p`` uses ``seed_of(p)``.
    One sample per pixel per call, with the box pixel filter, makes every pixel of a call the
    single deposit of one sample, so the image does not depend on how Mitsuba's threads interleave
    their atomic film updates (several samples of a pixel, or a wider filter, are summed in an order
    that varies from run to run: 1 half-float ulp in a few pixels). The passes are then summed in
    a fixed order here; each call's wavefront is one sample per pixel, so memory stays bounded.
    ``integrator`` replaces the scene's (the frame loop no longer uses this: ``bench frame``'s
    baseline of Mitsuba's ``path`` does).
    """
    import mitsuba as mi

    total = None
    for part in range(int(spp)):
        img = np.asarray(mi.render(scene, integrator=integrator, spp=1, seed=seed_of(part)), np.float64)[..., :3]
        total = img if total is None else total + img
    return total


# ----------------------------------------------------------------------------- leaf sources
class LeafSource:
    """Where leaf geometry comes from. Subclasses give ``n_leaves``, ``static`` and the three methods.

    ``static``: object/dict with ``species`` (N,), ``tint`` (N, 3) linear Rec.709, optional
    ``leaf_ids``, ``faces``, ``vertex_texcoords`` (see
    :func:`leafpipe.render.tracing.mitsuba_scene.build_scene`).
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

    def held(self) -> np.ndarray | None:
        """(N,) bool: the leaves that do not move from the shot's first frame on, or None (unknown)."""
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

    def held(self) -> np.ndarray:
        """(N,) bool: the leaves that stand still from the shot's first frame on: landed and settled
        (``ground.settle_time_s``) a frame before it. A function of the shot alone, so every chunk
        of a job holds the same leaves."""
        st = self.sim.state_at(self.frame_start, 0.0)
        t0 = self.sim.time_of(self.frame_start)
        land = np.asarray(st.landing_time, np.float64).reshape(-1)
        return np.isfinite(land) & (land + float(self.sim.params.settle_time) + 1.0 / self.fps <= t0)

    def displacement(self, state, frame, positions):
        """Rigid motion over one frame from the state's velocity and angular velocity, computed in
        Dr.Jit (:func:`rigid_displacement`) when the positions are a Dr.Jit array."""
        if isinstance(positions, np.ndarray):
            return rigid_vertex_displacement(positions, _np(state.position, 3), _np(state.velocity, 3),
                                             _np(state.angular_velocity, 3), 1.0 / self.fps)
        return rigid_displacement(positions, state.position, state.velocity, state.angular_velocity,
                                  1.0 / self.fps)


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
    """Seconds per stage: ``lap(stage)`` adds the time since the previous lap (or the start)."""

    def __init__(self):
        self.t = {k: 0.0 for k in STAGES}
        self.last = time.perf_counter()

    def lap(self, stage: str) -> None:
        self.t[stage] += time.perf_counter() - self.last
        self.last = time.perf_counter()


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
            "leafpipe/colourSpace": shot.outputs.exr.colour_space,
            "leafpipe/previewExposure": float(shot.outputs.preview.exposure_ev),
            "leafpipe/previewView": shot.outputs.preview.view,
            "leafpipe/exposureScale": float(exposure_scale(shot.camera))}


def frame_is_complete(path, config_hash: str) -> bool:
    """An EXR at ``path`` that reads back whole and whose header carries ``config_hash``."""
    if not os.path.exists(path):
        return False
    try:
        from leafpipe.render.outputs.exr import read_exr

        _, header = read_exr(path)
    except Exception:  # noqa: BLE001 - unreadable means incomplete: render it again
        return False
    return header.get("leafpipe/configHash") == config_hash


def render_frames(loaded_shot, frames, out_template: str, *, on_progress=None, leaf_source: LeafSource | None = None,
                  log_json=None, force: bool = True, command_line: str | None = None, writer=None,
                  progress: bool = True, hold: bool | None = None) -> list[FrameReport]:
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
        writer: replaces :func:`leafpipe.render.outputs.exr.write_exr` (tests).
        progress: report the stages and the frames to :mod:`leafpipe.progress` (what ``leafpipe
            render`` prints on stderr); False: report nothing.
        hold: the leaves that stand still all shot in a scene of their own
            (:class:`leafpipe.render.tracing.held.HeldLeaves`); None: where it pays (the default).

    Returns:
        One :class:`FrameReport` per frame, with the seconds of each stage.
    """
    from leafpipe.render.outputs.exr import write_exr

    # 1. The frames to render; nothing to do when every one is complete.
    frames, paths = frames_to_render(loaded_shot, frames, out_template, force)
    if not frames and not force:
        return []
    named = writer is None              # the frame lines name the EXR (a custom writer's: none)
    writer = writer or write_exr
    with contextlib.ExitStack() as stack:
        if not progress:
            stack.enter_context(progress_events.muted())
        # 2. Assets, simulation and scene, once (bad assets are refused here, before any folder is made).
        job = _prepare(loaded_shot, leaf_source, frames, command_line or "", hold=hold)
        for d in sorted({os.path.dirname(os.path.abspath(p)) for p in paths}):
            os.makedirs(d, exist_ok=True)
        # 3. Per frame: render, write, report.
        reports: list[FrameReport] = []
        log = _log_sink(stack, log_json, paths, loaded_shot.shot.name)
        progress_events.frames_started("render", len(frames))
        for done, (frame, path) in enumerate(zip(frames, paths, strict=True), start=1):
            progress_events.frame_started(frame)
            rep = _render_frame(job, frame, path, writer)
            reports.append(rep)
            if log is not None:
                _append_line(log, rep.json(), own=log_json is None)
            progress_events.frame_done(frame, rep.path if named else "")
            if on_progress:
                on_progress(rep, done, len(frames))
        progress_events.frames_ended()
    return reports


def frames_to_render(loaded_shot, frames, out_template: str, force: bool) -> tuple[list[int], list[str]]:
    """The frames to render and their EXR paths; the temporary files of killed earlier runs removed.

    Args:
        loaded_shot: the :class:`leafpipe.config.LoadedShot`.
        frames: integer frames.
        out_template: EXR path with a ``####`` run.
        force: keep every frame; else drop the frames whose EXR is complete (reads back whole, with
            this shot's config hash in its header), so re-running a job is idempotent.

    Returns:
        ``(frames, paths)``, in the order given.
    """
    from leafpipe.atomic import remove_stale_temps
    from leafpipe.frames import frame_path

    frames = [int(f) for f in frames]
    paths = [frame_path(out_template, f) for f in frames]
    for p in paths:
        remove_stale_temps(p)
    if force:
        return frames, paths
    config_hash = loaded_shot.config_hash()
    todo = [(f, p) for f, p in zip(frames, paths, strict=True) if not frame_is_complete(p, config_hash)]
    return [f for f, _ in todo], [p for _, p in todo]


@dataclass
class _Job:
    """What every frame of one :func:`render_frames` call shares, built once."""

    loaded: object
    source: LeafSource
    scene: object
    params: object
    info: object                  # render.tracing.mitsuba_scene.SceneInfo
    leaf_ids: object              # render.tracing.aovs.LeafIds, None without leaves
    types: dict                   # EXR channel -> HALF / FLOAT
    base_header: dict             # all but leafpipe/frame is constant
    integrator: object = None     # the scene's render.tracing.integrator.LeafpipeIntegrator
    context: object = None        # its render.tracing.integrator.FrameContext
    simplifier: object = None     # render.tracing.simplify.Simplifier (render.simplify), or None
    held_positions: object = None  # the (12N,) quads of the first frame (the held leaves'), with a simplifier
    simplify_faces: dict = field(default_factory=dict)   # the held leaves' camera when last simplified


def _prepare(loaded_shot, leaf_source: LeafSource | None, frames: list[int], command_line: str,
             leaf_instance: bool | None = None, hold: bool | None = None) -> _Job:
    """Assets checked first (bad files fail before any work), then the leaf source and the scene
    (``leaf_instance``: see :func:`leafpipe.render.tracing.mitsuba_scene.build_scene`; None: where
    it pays, :func:`leafpipe.render.tracing.bvh_costs.leaf_instance_pays`; ``hold``: the leaves
    that stand still all shot in a scene of their own, :class:`leafpipe.render.tracing.held.HeldLeaves`;
    None: where it pays, :func:`leafpipe.render.tracing.bvh_costs.held_pays`)."""
    from leafpipe.render.tracing.integrator import frame_context, register
    from leafpipe.render.tracing.held import set_held_positions
    from leafpipe.render.tracing.mitsuba_scene import build_scene, check_assets

    check_assets(loaded_shot)
    register()                          # the integrator the scene names, for this variant
    source = leaf_source if leaf_source is not None else SimLeafSource(loaded_shot)
    n = int(source.n_leaves)
    leaf_instance, held = _leaf_layout(loaded_shot, source, leaf_instance, hold)
    held_positions = None
    with progress_events.stage("scene and BVH build", _scene_text(loaded_shot, n, held)):
        scene, params, info = build_scene(loaded_shot, n, source.static, leaf_instance=leaf_instance, held=held)
        if info.held is not None:           # they stand still: their quads at the first frame, once
            start = int(loaded_shot.shot.frames.start)
            held_positions = _evaluated(source.vertex_positions(_evaluated(source.state(start, 0.0))))
            if not loaded_shot.shot.render.simplify.enabled:     # else built per camera (_simplify_held)
                set_held_positions(info.held, held_positions)
    leaf_ids = _leaf_ids(source) if n else None
    integrator = scene.integrator()
    integrator.context = frame_context(info, leaf_ids)
    integrator.held_scene = info.held.scene if info.held is not None else None
    job = _Job(loaded_shot, source, scene, params, info, leaf_ids,
               channel_types(list(loaded_shot.shot.outputs.exr.layers), loaded_shot.shot.render.denoise,
                             has_holdouts(loaded_shot.shot), loaded_shot.shot.render.adaptive.threshold > 0),
               header_for(loaded_shot, frames[0] if frames else 0, command_line), integrator,
               integrator.context)
    if n and loaded_shot.shot.render.simplify.enabled:
        job.simplifier, job.held_positions = _simplifier(loaded_shot, source, info), held_positions
    return job


def _simplifier(loaded_shot, source: LeafSource, info):
    """The shot's :class:`leafpipe.render.tracing.simplify.Simplifier` (``render.simplify``)."""
    from leafpipe.render.tracing.leaves import leaf_statics
    from leafpipe.render.tracing.simplify import Simplifier

    n = int(source.n_leaves)
    species, tint = leaf_statics(source.static, n, loaded_shot.shot)
    static = source.static
    ids = static.get("leaf_ids") if isinstance(static, dict) else getattr(static, "leaf_ids", None)
    return Simplifier(loaded_shot.shot, np.arange(n) if ids is None else np.asarray(ids), tint, species)


def _scene_text(loaded_shot, n: int, held) -> str:
    """What the scene stage builds, for its message."""
    shot = loaded_shot.shot
    w, h = shot.render.resolution
    still = f" ({int(held.sum())} standing still, in a BVH built once)" if held is not None else ""
    return f"{n} leaves{still}, {len(shot.set)} set piece(s), {w}x{h} at {shot.render.spp} spp"


def _leaf_layout(loaded_shot, source: LeafSource, leaf_instance: bool | None, hold: bool | None):
    """(leaf_instance, held): whether the moving leaves are instanced, and the (N,) mask of the
    leaves held in a scene of their own (or None: also when none or all of them stand still).
    None arguments: where it pays, from the shot's settings alone
    (:func:`leafpipe.render.tracing.bvh_costs.held_pays`,
    :func:`~leafpipe.render.tracing.bvh_costs.leaf_instance_pays`)."""
    from leafpipe.render.tracing.bvh_costs import held_pays, leaf_instance_pays

    n = int(source.n_leaves)
    r = loaded_shot.shot.render
    w, h = r.resolution
    updates = len(shutter_offsets(r.motion_blur.shutter_deg, r.motion_blur.samples))
    samples = int(w) * int(h) * max(int(r.spp), updates)
    held = source.held() if n and hold is not False else None
    if held is not None and (held.all() or not held.any()):     # the split needs leaves on both sides
        held = None
    if held is not None and hold is None and not held_pays(n, int(held.sum()), updates, samples):
        held = None
    if leaf_instance is None:           # the leaves that move are the ones rebuilt
        leaf_instance = leaf_instance_pays(n - (0 if held is None else int(held.sum())), updates, samples)
    return leaf_instance, held


def _leaf_ids(source: LeafSource):
    """The :class:`leafpipe.render.tracing.aovs.LeafIds` of the source's leaves (0..N-1 unless it
    names them)."""
    static = source.static
    ids = static.get("leaf_ids") if isinstance(static, dict) else getattr(static, "leaf_ids", None)
    return LeafIds(np.arange(int(source.n_leaves)) if ids is None else np.asarray(ids))


def _log_sink(stack: contextlib.ExitStack, log_json, paths: list[str], shot_name: str):
    """The stream for the per-frame JSON lines, or None: ``log_json`` itself, ``False`` for none,
    ``None`` for ``<shot>.render.jsonl`` beside the first EXR (appended; ``stack`` closes it)."""
    if log_json is None and paths:
        log_path = Path(paths[0]).parent / f"{shot_name}.render.jsonl"
        log_path.parent.mkdir(parents=True, exist_ok=True)
        return stack.enter_context(open(log_path, "a", encoding="utf-8"))
    return log_json or None


def _append_line(log, line: str, own: bool) -> None:
    """One JSON line, flushed; a failure (a full disk) is one line naming the log, whose file is
    closed (``own``) so that its unwritten buffer does not fail again at the end."""
    try:
        log.write(line + "\n")
        log.flush()
    except OSError as e:
        if own:
            with contextlib.suppress(OSError):
                log.close()
        raise LeafpipeError(f"cannot write {getattr(log, 'name', 'the JSON log')}: {e.strerror or e}") from None


def _render_frame(job: _Job, frame: int, path: str, writer) -> FrameReport:
    """One frame: the motion-blurred beauty and AOVs in one pass, then the atomic EXR write."""
    from leafpipe.render.tracing.accumulate import aov_result

    shot, info = job.loaded.shot, job.info
    clock = _Clock()
    sums = _render_samples(job, frame, clock)
    aov = aov_result(sums, info, job.leaf_ids, info.camera(frame).far)
    beauty = sums.beauty(info.height, info.width)
    spp = getattr(sums, "spp", None)        # adaptive sampling: the samples traced per pixel
    del sums                    # the sample groups: not kept through the write (the frame's memory peak)
    clock.lap("aov")
    denoised = _denoised(job, beauty, aov)
    clock.lap("denoise")

    cam = info.camera(frame)
    ch, header = _frame_channels(job, frame, beauty, aov, denoised)
    if "spp" in job.types:
        ch["spp"] = (np.zeros(info.width * info.height) if spp is None else spp).reshape(
            info.height, info.width).astype(np.float32)
    stats = writer(path, ch, half_channels={c for c, v in job.types.items() if v == HALF},
                   compression=shot.outputs.exr.compression, header=header,
                   world_to_camera=cam.world_to_camera(), world_to_ndc=cam.world_to_ndc())
    clock.lap("write")
    return FrameReport(frame, path, clock.t, _report_clamps(frame, stats))


def _render_samples(job: _Job, frame: int, clock: _Clock):
    """The samples of ``frame``, reduced per pixel: a :class:`leafpipe.render.tracing.accumulate.FrameSums`.

    Sub-frame ``k`` (see :func:`shutter_offsets`) gets ``split_spp(spp, N)[k]`` samples; its tile
    ``t`` draws from the seed ``frame_seed(shot seed, frame, k, t)``. The offset-0 sub-frame is
    traced last (the scene is then left at the frame time).
    """
    from leafpipe.render.tracing.accumulate import FrameSums
    from leafpipe.render.tracing.integrator import render_tile, set_frame, tiles

    shot, info = job.loaded.shot, job.info
    r = shot.render
    offsets = shutter_offsets(r.motion_blur.shutter_deg, r.motion_blur.samples)
    spps = split_spp(r.spp, len(offsets))
    adaptive = r.adaptive.threshold > 0
    sums = FrameSums(info.width * info.height, info.n_leaves)
    want_motion = "motion.X" in job.types
    _simplify_held(job, frame)
    clock.lap("bvh_update")
    for k in sorted(range(len(offsets)), key=lambda k: (abs(offsets[k]) < 1e-12, k)):
        t = frame + offsets[k]
        state, pos = _pose(job, frame, offsets[k], clock)
        disp = job.source.displacement(state, frame, pos) if info.n_leaves and want_motion else None
        set_frame(job.context, info.camera(t), info.camera(t + 1.0), disp)
        clock.lap("simulate")
        if adaptive:
            sums.add_mean(_adaptive_subframe(job, frame, k, len(offsets), clock))
            continue
        sequence = _sobol_sequence(shot, frame, "sobol", sum(spps[:k]))
        for i, (p0, p1) in enumerate(tiles(info.width * info.height, spps[k])):
            tile = render_tile(job.scene, job.integrator, info.width, info.height, p0, p1, spps[k],
                               frame_seed(shot.seed, frame, k, i), pixel_filter=r.filter, sequence=sequence)
            clock.lap("render")
            sums.add(tile, p0, p1, spps[k])
            clock.lap("aov")
    return sums


def _sobol_sequence(shot, frame: int, key, first_index: int):
    """``render_tile``'s ``sequence`` (seed of ``(shot seed, frame, key)``, first sample index) with
    ``render.sampler: sobol``, else None: one sequence per frame (key ``"sobol"``), or per
    sub-frame under adaptive sampling (key ``k``), whose sub-frames take as many samples as they need."""
    return (frame_seed(shot.seed, frame, key), int(first_index)) if shot.render.sampler == "sobol" else None


def _adaptive_subframe(job: _Job, frame: int, k: int, n_sub: int, clock: _Clock):
    """Sub-frame ``k``'s samples by adaptive sampling (:mod:`.tracing.adaptive`); its tile ``t`` of
    pass ``j`` draws from ``frame_seed(shot seed, frame, "k:aj", t)``."""
    from leafpipe.render.tracing import adaptive
    from leafpipe.render.tracing.integrator import TILE_SAMPLES, render_tile

    shot, info = job.loaded.shot, job.info

    def trace(pixels, spp, tag, first_index):
        clock.lap("aov")
        sequence = _sobol_sequence(shot, frame, k, first_index)
        tile = render_tile(job.scene, job.integrator, info.width, info.height, 0, 0, spp,
                           frame_seed(shot.seed, frame, f"{k}:a{tag[0]}", tag[1]),
                           pixel_filter=shot.render.filter, pixels=pixels, sequence=sequence)
        clock.lap("render")
        return tile

    a = shot.render.adaptive
    p = adaptive.plan(a, split_spp(a.min_spp, n_sub)[k], split_spp(a.max_spp, n_sub)[k], n_sub)
    sums, _ = adaptive.render_subframe(trace, info.width, info.height, p, info.n_leaves, TILE_SAMPLES)
    clock.lap("aov")
    return sums


def _pose(job: _Job, frame: int, offset: float, clock: _Clock):
    """Leaves and camera of the scene at ``frame + offset``; returns (leaf state, vertex positions)."""
    from leafpipe.render.tracing.mitsuba_scene import set_camera, set_leaf_positions

    state = _evaluated(job.source.state(frame, offset))
    clock.lap("simulate")
    pos = _evaluated(job.source.vertex_positions(state))
    if job.simplifier is not None:
        pos = _simplified(job, pos, state, frame + offset)
    set_leaf_positions(job.params, job.info, pos)
    set_camera(job.params, job.info, frame + offset)
    clock.lap("geometry")
    job.params.update()
    clock.lap("bvh_update")
    return state, pos


def _simplified(job: _Job, pos, state, t: float):
    """The leaves' quads at time ``t`` after stochastic simplification (:mod:`.tracing.simplify`):
    left-out leaves collapse to their centres (degenerate quads no ray hits), the survivors' tints
    are set on the leaf mesh and in the AOV context (all leaves' quads are returned)."""
    import mitsuba as mi

    from leafpipe.render.tracing.leafmesh import gather_quads

    info, ctx = job.info, job.context
    vel = getattr(state, "velocity", None)
    pos, tint, k = job.simplifier.apply(gather_quads(pos, None), None if vel is None else mi.Vector3f(vel),
                                        info.camera(t))
    base = info.leaf_order if info.leaf_order is not None else np.arange(info.n_leaves)
    ctx.leaf_order = _leaf_tints(job.params, info.leaf_key, base, tint)
    ctx.leaf_tint = mi.Color3f(tint)
    return pos


def _leaf_tints(params, key: str, quad_leaves: np.ndarray, tint):
    """Set the tints ``tint`` (per leaf) on the faces of leaf mesh ``key`` of ``params``, whose quads
    are those of the leaves ``quad_leaves``; returns their order (mi.UInt32, the AOV context's).

    The mesh keeps all its faces: re-assigning a Mitsuba 3.9.1 mesh's ``faces`` between the
    motion-blur sub-frames of a frame corrupts what rays hit (measured: the default shot's frame
    1040 at 160x90 went 16-40 % darker with 2 or 3 sub-frames, with the same faces assigned
    again, and not at all with one), so left-out leaves stay in the BVH as collapsed quads."""
    import mitsuba as mi

    from leafpipe.render.tracing.simplify import face_tints

    order = mi.UInt32(np.asarray(quad_leaves, np.uint32))
    params[f"{key}.face_tint"] = face_tints(tint, order)
    return order


def _simplify_held(job: _Job, frame: int) -> None:
    """The held leaves simplified as seen at ``frame``: their BVH rebuilt when the camera moved since
    the last frame (they stand still, so nothing else changes what is kept)."""
    from leafpipe.render.tracing.held import set_held_positions
    from leafpipe.render.tracing.leafmesh import gather_quads
    from leafpipe.render.tracing.leaves import LEAF_KEY

    held = job.info.held
    if job.simplifier is None or held is None:
        return
    cam = job.info.camera(frame)
    key = np.concatenate([cam.origin, cam.forward, cam.up, [cam.focal_px]]).tobytes()
    if job.simplify_faces.get("held_camera") == key:
        return
    pos, tint, k = job.simplifier.apply(gather_quads(job.held_positions, None), None, cam)
    job.context.held_order = _leaf_tints(held.params, LEAF_KEY, np.asarray(held.order), tint)
    set_held_positions(held, pos)
    job.simplify_faces["held_camera"] = key


def _denoised(job: _Job, beauty: np.ndarray, aov) -> np.ndarray | None:
    """The denoised beauty (linear Rec.709, :func:`leafpipe.render.outputs.denoise.denoise`) guided by the
    AOV pass's albedo and normal, or None when the ``denoised`` layer is off."""
    if "denoised.R" not in job.types:
        return None
    from leafpipe.render.outputs.denoise import denoise

    return denoise(beauty, aov.albedo, aov.normal)


def _frame_channels(job: _Job, frame: int, beauty: np.ndarray, aov,
                    denoised: np.ndarray | None = None) -> tuple[dict, dict]:
    """The EXR channels (see the module docstring) and header of one frame.

    Args:
        job: the call's shared :class:`_Job` (channel types, scene info, header).
        frame: the frame (``leafpipe/frame``).
        beauty: linear Rec.709 RGB (H, W, 3).
        aov: the frame's :class:`leafpipe.render.tracing.aovs.AovResult`.
        denoised: the denoised beauty, linear Rec.709 RGB (H, W, 3), or None (no layer).

    Returns:
        ``(channels, header)``: channel name -> (H, W) array in the output colour space where colour,
        and the header with the Cryptomatte metadata of the layers written.
    """
    from leafpipe.colour import rec709_to_working
    from leafpipe.render.outputs import cryptomatte as cm
    types, info, space = job.types, job.info, job.loaded.shot.outputs.exr.colour_space
    rgb = rec709_to_working(beauty, space)
    ch = {"R": rgb[..., 0], "G": rgb[..., 1], "B": rgb[..., 2], "A": aov.alpha}
    if denoised is not None:
        den = rec709_to_working(denoised, space)
        ch.update({f"denoised.{c}": den[..., i] for i, c in enumerate("RGB")})
    if "Z" in types:
        ch["Z"] = aov.depth
    if "N.X" in types:
        ch.update({f"N.{c}": aov.normal[..., i] for i, c in enumerate("XYZ")})
    if "albedo.R" in types:
        alb = rec709_to_working(aov.albedo.astype(np.float64), space)
        ch.update({f"albedo.{c}": alb[..., i] for i, c in enumerate("RGB")})
    if "motion.X" in types:
        ch["motion.X"], ch["motion.Y"] = aov.motion[..., 0], aov.motion[..., 1]
    if "shadow.R" in types:         # ratios of linear Rec.709 channels (grey where the sun and sky are blocked alike)
        shadow = aov.shadow if aov.shadow is not None else np.ones((info.height, info.width, 3))
        ch.update({f"shadow.{c}": shadow[..., i] for i, c in enumerate("RGB")})
    header = dict(job.base_header, **{"leafpipe/frame": int(frame)})
    object_names = [o.name for o in info.objects] + ([LEAF_OBJECT] if info.n_leaves else [])
    for typ, ranked, names, ids in (("CryptoLeaf", aov.crypto_leaf, aov.leaf_names, aov.leaf_float_ids),
                                    ("CryptoObject", aov.crypto_object, object_names, None)):
        if f"{typ}00.R" in types:
            ch.update(cm.layer_channels(typ, ranked, info.width, info.height))
            header.update(cm.metadata(typ, cm.manifest(names, ids), validate=False))
    return ch, header


def _report_clamps(frame: int, stats) -> dict:
    """Channel -> values the writer clamped (non-finite, or out of half range), warned on stderr."""
    clamped: dict = {}
    for counts in (getattr(stats, "nonfinite", None) or {}, getattr(stats, "half_overflow", None) or {}):
        for c, k in counts.items():
            clamped[c] = clamped.get(c, 0) + int(k)
    if clamped:
        print(f"leafpipe: warning: frame {frame}: clamped {sum(clamped.values())} non-finite or "
              f"out-of-range values ({', '.join(f'{c}: {k}' for c, k in sorted(clamped.items()))})",
              file=sys.stderr)
    return clamped


def _evaluated(x):
    """Force Dr.Jit to compute ``x`` now, so each stage's time is its own (lazy arrays otherwise
    run inside the next stage)."""
    if x is not None and not isinstance(x, (np.ndarray, float, int)):
        import drjit as dr

        dr.eval(x)
        dr.sync_thread()        # LLVM kernels run asynchronously
    return x
