"""The denoised beauty: Intel Open Image Denoise (OIDN 2.5) guided by the albedo and normal AOVs.

Binding: ``mitsuba-oidn`` (BSD-3, Mitsuba's authors). It shares Dr.Jit's thread pool, accepts numpy
and Dr.Jit arrays, and is a third of the size of ``pyoidn`` for the same OIDN core (measured side
by side in ``benchmarks/oidn_bindings.py``; see ``benchmarks/README.md``).

Colour space: OIDN's ``RT`` filter is trained on linear HDR renders with sRGB/Rec.709 primaries,
so :func:`denoise` works in **linear Rec.709**, the renderer's own space and the one the albedo AOV
comes in; the frame loop converts its result to the output space (ACEScg by default) afterwards,
as it does the raw beauty. Inputs want the box pixel filter (unfiltered pixels): the sensor uses it.

Determinism (bit-identical frames under any chunking, rerun or backend) and safety:

* Always OIDN's CPU device, never a GPU, even when the render runs on CUDA (numpy inputs would
  otherwise pick "the fastest physical device").
* A fixed :data:`THREADS` threads. OIDN's output bits depend on its thread count (measured: 1, 2
  and 5 threads give one result, 3, 4 and 8 another, 16 a third; about 3e-6 relative), so the
  machine's core count must not choose it: OIDN gets a private pool of that many threads
  (``Device.num_threads``; the default, 0, would use Dr.Jit's pool, sized by the machine).
* ``gc.collect()`` right after the call: without it the binding's cyclic garbage was collected
  later inside the simulation's frozen Dr.Jit function and aborted the process (``RecordThreadState::
  enqueue_host_func(): this function cannot be recorded!``; 4 of 5 runs of the render tests).
* Same input twice in one process, or in two processes, gives the same bits (measured).
* **Not** guaranteed across CPU instruction sets: OIDN picks its kernels by ISA (AVX-512 here,
  AVX2 or NEON elsewhere), which may round differently. A farm whose machines mix ISAs may see
  denoised pixels that differ in the last bits between frames rendered on different machines;
  the raw beauty and the AOVs are unaffected.
"""

from __future__ import annotations

import functools
import gc

import numpy as np

THREADS = 4          # fixed: OIDN's result depends on its thread count (see the module docstring)
_HALF_MAX = float(np.finfo(np.float16).max)


@functools.lru_cache(maxsize=1)
def _device():
    """The process's OIDN CPU device with a private pool of :data:`THREADS` threads."""
    import mitsuba_oidn as oidn

    dev = oidn.Device(oidn.DeviceType.CPU)
    dev.num_threads = THREADS
    return dev


def _image(a, lo: float, hi: float) -> np.ndarray:
    """(H, W, 3) float32, contiguous, finite and within [lo, hi] (NaN -> 0)."""
    a = np.nan_to_num(np.asarray(a, np.float64)[..., :3], nan=0.0, posinf=hi, neginf=lo)
    return np.ascontiguousarray(np.clip(a, lo, hi), np.float32)


def denoise(beauty: np.ndarray, albedo: np.ndarray, normal: np.ndarray) -> np.ndarray:
    """OIDN's ``RT`` filter (HDR, high quality) on the beauty, guided by albedo and normal.

    Args:
        beauty: linear Rec.709 RGB (H, W, 3), box-filtered pixels; NaN and negative values are
            taken as 0, and values above the half-float range clamped to it.
        albedo: linear Rec.709 albedo (H, W, 3) in [0, 1] (premultiplied by coverage, as the AOV is).
        normal: shading normals (H, W, 3) in [-1, 1], world space (need not be unit length).

    Returns:
        The denoised beauty, linear Rec.709 RGB float64 (H, W, 3). The same inputs give the same
        bits on every machine with the same CPU instruction set (see the module docstring).
    """
    import mitsuba_oidn as oidn

    color = _image(beauty, 0.0, _HALF_MAX)
    out = np.empty_like(color)     # filled in place: OIDN shares host arrays, no buffers of its own
    oidn.denoise(color, _image(albedo, 0.0, 1.0), _image(normal, -1.0, 1.0), hdr=True,
                 quality=oidn.Quality.High, device=_device(), output=out)
    gc.collect()    # the binding's cyclic garbage now, not inside a later frozen Dr.Jit function
    return out.astype(np.float64)
