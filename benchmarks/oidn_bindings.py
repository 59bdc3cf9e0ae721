"""Side-by-side measurement of the two OIDN bindings (mitsuba-oidn, pyoidn) on one machine.

Usage: python benchmarks/oidn_bindings.py BINDING THREADS   (one binding per process, so peak RSS
is its own); prints one JSON line: seconds per call (median of 3 after a warm-up) at 480x270 and
960x540, peak RSS, and the sha256 of each output (determinism: two calls, and across THREADS).
Inputs are a fixed synthetic HDR image (smooth shading x noise), albedo and normals, float32.
"""

import hashlib
import json
import resource
import sys
import time

import numpy as np


def inputs(w, h):
    rng = np.random.default_rng(7)
    y, x = np.mgrid[0:h, 0:w] / max(w, h)
    base = np.stack([0.2 + x, 0.3 + 0.5 * y, 0.1 + x * y], -1)
    color = (base * rng.exponential(1.0, (h, w, 3))).astype(np.float32)
    albedo = np.clip(base, 0, 1).astype(np.float32)
    n = np.stack([np.sin(8 * x), np.cos(8 * y), np.ones_like(x)], -1)
    normal = (n / np.linalg.norm(n, axis=-1, keepdims=True)).astype(np.float32)
    return color, albedo, normal


def mitsuba_denoiser(threads):
    import mitsuba_oidn as mo

    dev = mo.Device(mo.DeviceType.CPU)
    dev.num_threads = threads
    return lambda c, a, n: np.asarray(mo.denoise(c, a, n, hdr=True, device=dev))


def pyoidn_denoiser(threads):
    import pyoidn
    from pyoidn.denoise import _DeviceResources, _denoiser

    dev = pyoidn.Device()
    dev.set_int("numThreads", threads)
    dev.commit()
    _denoiser._resources[("cpu", 0, 0)] = _DeviceResources(dev, None)
    return lambda c, a, n: pyoidn.denoise(c, a, n, hdr=True)


def main():
    binding, threads = sys.argv[1], int(sys.argv[2])
    rss0 = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    den = {"mitsuba-oidn": mitsuba_denoiser, "pyoidn": pyoidn_denoiser}[binding](threads)
    out = {"binding": binding, "threads": threads}
    for w, h in ((480, 270), (960, 540)):
        c, a, n = inputs(w, h)
        first = den(c, a, n)
        times = []
        for _ in range(3):
            t = time.perf_counter()
            again = den(c, a, n)
            times.append(time.perf_counter() - t)
        out[f"{w}x{h}_s"] = round(sorted(times)[1], 4)
        out[f"{w}x{h}_sha"] = hashlib.sha256(np.ascontiguousarray(first).tobytes()).hexdigest()[:16]
        out[f"{w}x{h}_repeat_identical"] = bool(np.array_equal(first, again))
    out["peak_rss_mib"] = round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, 1)
    out["rss_before_import_mib"] = round(rss0 / 1024, 1)
    print(json.dumps(out))


if __name__ == "__main__":
    main()
