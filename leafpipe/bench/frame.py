"""``bench frame``: one rendered frame's stage breakdown and peak memory, and the one-pass
integrator (beauty and every AOV) against Mitsuba's ``path`` (beauty only) on the same scene."""

from __future__ import annotations

import resource
import tempfile
import time
from pathlib import Path


def bench_frame(loaded, frame: int | None = None, compare: bool = True, sequence: bool = True) -> dict:
    """Render one frame twice (the first warms the JIT kernel cache) and report the second's stages.

    Args:
        loaded: the :class:`leafpipe.config.LoadedShot`.
        frame: the frame (default: the shot's first).
        compare: also time, in this run and on the same posed scene, leafpipe's one-pass
            integrator against Mitsuba's ``path`` (one sample per pixel per call, as the old frame
            loop did; key ``vs_path``).
        sequence: also render frames ``frame - 1`` and ``frame`` (at the shot's first frame: it and the
            next) in one call and report the second (key ``sequence``): the steady state of a farm
            chunk, consecutive frames of one job, where the single-frame ``stages`` (a fresh call
            per frame) also pay seeking the simulation from the shot start.

    Returns:
        ``{"frame", "resolution", "spp", "clamp", "motion_blur_samples", "leaves",
        "first_call_s", "first_frame_stages", "stages": {...}, "total_s", "non_render_share",
        "aov_share", "peak_rss_mib"[, "sequence"][, "vs_path"]}``.
        ``non_render_share`` is the pipeline around the ray tracing (simulate, geometry, BVH update,
        write) over the frame total; ``aov_share`` is the host-side reduction of the AOV samples
        (the integrator traces them with the beauty: no pass of its own); the rest is the render.
        ``sequence`` holds ``frames``, ``stages``, ``total_s`` and both shares of its last frame.
    """
    from leafpipe.render.frame import render_frames, shutter_offsets

    shot = loaded.shot
    frame = shot.frames.start if frame is None else int(frame)
    from leafpipe.atomic import scratch_dir

    with scratch_dir(Path(tempfile.gettempdir()) / "leafpipe-bench") as tmp:   # the one temp scheme
        template = f"{tmp}/{shot.name}.####.exr"
        t0 = time.perf_counter()
        first = render_frames(loaded, [frame], template, log_json=False, progress=False)[0]
        t1 = time.perf_counter()
        rep = render_frames(loaded, [frame], template, log_json=False, progress=False)[0]
        frames = [frame - 1, frame] if frame > shot.frames.start else [frame, frame + 1]
        seq = render_frames(loaded, frames, template, log_json=False, progress=False)[-1] if sequence else None
    out = {"frame": frame, "resolution": list(shot.render.resolution), "spp": shot.render.spp,
           "clamp": shot.render.clamp,
           "motion_blur_samples": len(shutter_offsets(shot.render.motion_blur.shutter_deg,
                                                      shot.render.motion_blur.samples)),
           "leaves": shot.leaves.count, "first_call_s": round(t1 - t0, 3),
           "first_frame_stages": {k: round(v, 4) for k, v in first.seconds.items()},
           **_stage_shares(rep.seconds)}
    if seq is not None:
        out["sequence"] = {"frames": frames, **_stage_shares(seq.seconds)}
    if compare:
        out["vs_path"] = compare_with_path(loaded, frame)
    out["peak_rss_mib"] = round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0, 1)
    return out


def _stage_shares(seconds: dict) -> dict:
    """``{"stages", "total_s", "non_render_share", "aov_share"}`` of one frame's stage seconds."""
    total = sum(seconds.values())
    return {"stages": {k: round(v, 4) for k, v in seconds.items()}, "total_s": round(total, 4),
            "non_render_share": round((total - seconds["render"] - seconds["aov"]) / total, 4) if total else 0.0,
            "aov_share": round(seconds["aov"] / total, 4) if total else 0.0}


def compare_with_path(loaded, frame: int, repeats: int = 2) -> dict:
    """Seconds of the frame's tracing: leafpipe's integrator (beauty + AOVs, one pass) against
    Mitsuba's ``path`` (the beauty alone), alternated ``repeats`` times after a warm-up of each, on
    one scene posed at each sub-frame by the frame loop's own steps (posing excluded from both).

    Returns:
        ``{"leafpipe_s", "path_s", "ratio"}`` (the best of the repeats; ``ratio`` = leafpipe /
        path: what the AOVs, the clamp and the horizon cost over the beauty alone).
    """
    import mitsuba as mi

    from leafpipe.render import frame as fr
    from leafpipe.render.tracing.accumulate import FrameSums, aov_result
    from leafpipe.render.tracing.integrator import render_tile, set_frame, tiles

    # one plain scene, no held leaves: Mitsuba's path traces a single scene
    job = fr._prepare(loaded, None, [frame], "", leaf_instance=False, hold=False)
    shot, info = loaded.shot, job.info
    offsets = fr.shutter_offsets(shot.render.motion_blur.shutter_deg, shot.render.motion_blur.samples)
    spps = fr.split_spp(shot.render.spp, len(offsets))
    path = mi.load_dict({"type": "path", "max_depth": int(shot.render.max_depth)})
    n_pix = info.width * info.height

    def timed_subframes(trace) -> float:
        spent = 0.0
        for k in sorted(range(len(offsets)), key=lambda k: (abs(offsets[k]) < 1e-12, k)):
            state, pos = fr._pose(job, frame, offsets[k], fr._Clock())
            disp = job.source.displacement(state, frame, pos) if info.n_leaves else None
            t = time.perf_counter()
            trace(k, disp)
            spent += time.perf_counter() - t
        return spent

    def ours(k, disp):
        t = frame + offsets[k]
        set_frame(job.context, info.camera(t), info.camera(t + 1.0), disp)
        sums = FrameSums(n_pix, info.n_leaves)
        for i, (p0, p1) in enumerate(tiles(n_pix, spps[k])):
            sums.add(render_tile(job.scene, job.integrator, info.width, info.height, p0, p1, spps[k],
                                 fr.frame_seed(shot.seed, frame, k, i)), p0, p1, spps[k])
        aov_result(sums, info, job.leaf_ids, info.camera(frame).far)

    def path_only(k, disp):
        fr.render_passes(job.scene, spps[k], n_pix, lambda p: fr.frame_seed(shot.seed, frame, k, p), path)

    runs = {"leafpipe_s": ours, "path_s": path_only}
    best = {k: float("inf") for k in runs}
    for rep in range(repeats + 1):               # the first round warms the kernel caches
        for key, fn in runs.items():
            s = timed_subframes(fn)
            if rep:
                best[key] = min(best[key], s)
    base = best["path_s"]
    return {**{k: round(v, 4) for k, v in best.items()},
            "ratio": round(best["leafpipe_s"] / base, 4) if base else 0.0}
