"""``bench frame``: one rendered frame's stage breakdown and peak memory."""

from __future__ import annotations

import resource
import tempfile
import time


def bench_frame(loaded, frame: int | None = None) -> dict:
    """Render one frame twice (the first warms the JIT kernel cache) and report the second's stages.

    Returns:
        ``{"frame", "resolution", "spp", "leaves", "build_s", "first_frame_s", "stages": {...},
        "total_s", "non_render_share", "aov_share", "peak_rss_mib"}``. ``non_render_share`` is the
        pipeline around the ray tracing (simulate, geometry, BVH update, write) over the frame total;
        ``aov_share`` is our own AOV/Cryptomatte ray pass; the rest is Mitsuba's beauty render.
    """
    from leafpipe.render.frame import render_frames, shutter_offsets

    shot = loaded.shot
    frame = shot.frames.start if frame is None else int(frame)
    with tempfile.TemporaryDirectory(prefix="leafpipe-bench-") as tmp:
        template = f"{tmp}/{shot.name}.####.exr"
        t0 = time.perf_counter()
        first = render_frames(loaded, [frame], template, log_json=False, progress=False)[0]
        t1 = time.perf_counter()
        rep = render_frames(loaded, [frame], template, log_json=False, progress=False)[0]
    total = sum(rep.seconds.values())
    return {"frame": frame, "resolution": list(shot.render.resolution), "spp": shot.render.spp,
            "aov_spp": shot.render.aov_spp,
            "motion_blur_samples": len(shutter_offsets(shot.render.motion_blur.shutter_deg,
                                                       shot.render.motion_blur.samples)),
            "leaves": shot.leaves.count, "first_call_s": round(t1 - t0, 3),
            "first_frame_stages": {k: round(v, 4) for k, v in first.seconds.items()},
            "stages": {k: round(v, 4) for k, v in rep.seconds.items()}, "total_s": round(total, 4),
            "non_render_share": round((total - rep.seconds["render"] - rep.seconds["aov"]) / total, 4)
            if total else 0.0,
            "aov_share": round(rep.seconds["aov"] / total, 4) if total else 0.0,
            "peak_rss_mib": round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0, 1)}
