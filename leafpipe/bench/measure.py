"""What ``bench quality`` measures of a frame: relMSE against a reference, the time to reach a
target, the mean-luminance bias, and one render read back (:mod:`.quality`, :mod:`.levers`)."""

from __future__ import annotations

import math

import numpy as np

EPS = 0.01
TRIM = 1e-3          # fraction of pixels (largest errors) left out of the mean
_Y = np.array([0.2126, 0.7152, 0.0722])


def mean_luminance(img: np.ndarray) -> float:
    """Mean Rec.709-weighted luminance of an (H, W, 3) image."""
    return float((np.asarray(img, np.float64) @ _Y).mean())


def bias(img: np.ndarray, ref: np.ndarray) -> float:
    """Relative mean-luminance bias of ``img`` against ``ref``."""
    y = mean_luminance(ref)
    return (mean_luminance(img) - y) / y if y > 0 else 0.0


def rel_mse(x: np.ndarray, ref: np.ndarray, trim: float = TRIM) -> float:
    """Relative MSE of ``x`` against ``ref`` (H, W, 3): the mean over pixels of the channel mean
    of (x - ref)^2 / (ref^2 + 0.01), leaving out the ``trim`` fraction of pixels with the largest."""
    x, ref = np.asarray(x, np.float64), np.asarray(ref, np.float64)
    per_pixel = np.sort(((x - ref) ** 2 / (ref * ref + EPS)).reshape(-1, x.shape[-1]).mean(axis=1))
    keep = per_pixel.size - int(per_pixel.size * float(trim))
    return float(per_pixel[:max(keep, 1)].mean())


def with_render(loaded, **fields):
    """A copy of the :class:`leafpipe.config.LoadedShot` with ``render`` fields replaced."""
    from leafpipe.config.loader import LoadedShot

    shot = loaded.shot
    shot = shot.model_copy(update={"render": shot.render.model_copy(update=fields)})
    return LoadedShot(shot, loaded.path, loaded.raw, loaded.overrides, loaded.lines)


def _render(loaded, frame: int, tmp: str, name: str) -> tuple[dict, dict]:
    """Render ``frame`` to ``tmp/name.####.exr``; return (RGB layers read back, stage seconds)."""
    from leafpipe.render.outputs.exr import read_exr
    from leafpipe.render.frame import render_frames

    rep = render_frames(loaded, [frame], f"{tmp}/{name}.####.exr", log_json=False, progress=False)[0]
    ch, _ = read_exr(rep.path)
    layers = {"beauty": np.stack([ch[c] for c in "RGB"], -1).astype(np.float64)}
    if "denoised.R" in ch:
        layers["denoised"] = np.stack([ch[f"denoised.{c}"] for c in "RGB"], -1).astype(np.float64)
    return layers, rep.seconds


def time_to_reach(seconds: list[float], errors: list[float], target: float) -> float | None:
    """Seconds at which a (seconds, relMSE) curve first reaches ``target``, log-log interpolated
    between the measured points around it; the first point's seconds if it starts below; None if
    it never gets there."""
    if errors[0] <= target:
        return seconds[0]
    for (t0, e0), (t1, e1) in zip(zip(seconds, errors, strict=True), zip(seconds[1:], errors[1:], strict=True), strict=False):
        if e1 <= target < e0:
            f = (math.log(e0) - math.log(target)) / (math.log(e0) - math.log(e1))
            return math.exp(math.log(t0) + f * (math.log(t1) - math.log(t0)))
    return None


