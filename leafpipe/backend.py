"""Choosing the Dr.Jit backend (and the matching Mitsuba variant) once, at the entry point.

Stage code never imports a backend at module level: it asks :func:`current` for the array module
(``drjit.llvm.ad`` or ``drjit.cuda.ad``) when it runs, so the LLVM (CPU) and CUDA (GPU) paths are the
same code.

Dr.Jit 1.5's LLVM backend needs libLLVM 19 on these machines: LLVM 15 and 16 abort with
"Cannot select ... fminimum/fmaximum" and 14 is refused. :func:`init_backend` checks
``drjit.detail.llvm_version()`` and raises :class:`~leafpipe.errors.BackendError` (exit status 2) with
what to install when it is missing.
"""

from __future__ import annotations

import glob
import os
from dataclasses import dataclass
from types import ModuleType
from typing import Any

from leafpipe.errors import BackendError

BACKENDS = ("llvm", "cuda")
MIN_LLVM = (19, 0, 0)
VARIANTS = {"llvm": "llvm_ad_rgb", "cuda": "cuda_ad_rgb"}
_LLVM_CANDIDATES = (
    "/usr/lib/x86_64-linux-gnu/libLLVM-19.so",
    "/usr/lib/x86_64-linux-gnu/libLLVM.so.19.1",
    "/usr/lib/llvm-19/lib/libLLVM-19.so",
    "/usr/lib/llvm-19/lib/libLLVM.so",
    "/usr/lib/aarch64-linux-gnu/libLLVM-19.so",
)
LLVM_HELP = ("install libLLVM 19 (Debian/Ubuntu: `apt-get install libllvm19`, or run `make setup`) "
             "or point DRJIT_LIBLLVM_PATH at a libLLVM-19.so")


@dataclass(frozen=True)
class Backend:
    """The backend in use: its name, Mitsuba variant and Dr.Jit array module."""

    name: str
    variant: str
    module: ModuleType

    @property
    def is_cuda(self) -> bool:
        return self.name == "cuda"


_current: Backend | None = None


def prepare_llvm_env() -> None:
    """Point Dr.Jit at libLLVM 19 unless the user already chose a library.

    Without this, Dr.Jit's glob may pick an older libLLVM (14/15/16) that is also installed.
    Must run before the LLVM backend is first used; it has no effect afterwards.
    """
    if os.environ.get("DRJIT_LIBLLVM_PATH"):
        return
    for path in _LLVM_CANDIDATES + tuple(sorted(glob.glob("/usr/lib/llvm-19/lib/libLLVM*.so*"))):
        if os.path.exists(path):
            os.environ["DRJIT_LIBLLVM_PATH"] = path
            return


def check_llvm() -> tuple[int, int, int]:
    """Return the libLLVM version Dr.Jit loaded; raise BackendError if it is missing or too old."""
    prepare_llvm_env()
    import drjit as dr

    version = tuple(dr.detail.llvm_version())
    if version[0] < 0:
        lib = os.environ.get("DRJIT_LIBLLVM_PATH", "libLLVM.so")
        raise BackendError(f"backend llvm: Dr.Jit could not load libLLVM ({lib}); {LLVM_HELP}")
    if version < MIN_LLVM:
        found = ".".join(map(str, version))
        raise BackendError(f"backend llvm: Dr.Jit loaded libLLVM {found}, which Dr.Jit 1.5 cannot use "
                           f"(15/16 crash, 14 is refused); {LLVM_HELP}")
    return version  # type: ignore[return-value]


def check_cuda() -> None:
    """Raise BackendError unless a CUDA device is usable by Dr.Jit."""
    import drjit as dr

    if not dr.has_backend(dr.JitBackend.CUDA):
        raise BackendError("backend cuda: no CUDA device or driver found by Dr.Jit; "
                           "run on a machine with an NVIDIA GPU and driver, or use --backend llvm")


def init_backend(name: str = "llvm") -> Backend:
    """Check and select the backend ``name`` ('llvm' or 'cuda') for Dr.Jit and Mitsuba.

    Idempotent for the same name. Raises BackendError for an unknown or unusable backend.
    """
    global _current
    if name not in BACKENDS:
        raise BackendError(f"backend: unknown backend {name!r} (expected one of: {', '.join(BACKENDS)})")
    if _current is not None and _current.name == name:
        return _current
    if name == "llvm":
        check_llvm()
    else:
        check_cuda()
    import mitsuba as mi

    if name == "llvm":
        import drjit.llvm.ad as module
    else:
        import drjit.cuda.ad as module
    mi.set_variant(VARIANTS[name])
    _current = Backend(name=name, variant=VARIANTS[name], module=module)
    return _current


def current() -> Backend:
    """The backend chosen by :func:`init_backend` (LLVM is chosen on first use if none was)."""
    return _current if _current is not None else init_backend("llvm")


# ----------------------------------------------------------------------------- LLVM packet width
# Dr.Jit's LLVM kernels store every output with non-temporal stores, one vector per output per
# iteration. At the AVX2 width (8 floats = 32 bytes) a kernel with more than three outputs keeps
# more half-filled 64-byte write-combining lines open than the core has buffers, and its stores
# fall to about a quarter of the streaming rate (measured here: 16 outputs 7.8 GB/s at width 8,
# 31.9 GB/s at width 16). Width 16 writes whole cache lines. Dr.Jit's Python API does not expose
# the width, so the C entry points of libdrjit-core are called directly; Mitsuba's kernels keep
# the default width (16 makes its path tracer slower here), so the width is set only around the
# simulation kernels (:func:`llvm_packet_width`).
_JIT_SET_TARGET = "_Z19jit_llvm_set_targetPKcS0_j"     # jit_llvm_set_target(cpu, features, width)
_JIT_TARGET_CPU = "_Z19jit_llvm_target_cpuv"
_JIT_TARGET_FEATURES = "_Z24jit_llvm_target_featuresv"
_JIT_VECTOR_WIDTH = "_Z21jit_llvm_vector_widthv"
_jit_core: Any = None
_native_width: int | None = None


def _core():
    """libdrjit-core's width entry points via ctypes, or None where they are not exported."""
    global _jit_core, _native_width
    if _jit_core is None:
        import ctypes

        import drjit as dr

        _jit_core = False
        path = os.path.join(os.path.dirname(dr.__file__), "libdrjit-core.so")
        try:
            lib = ctypes.CDLL(path)
            fns = [getattr(lib, s) for s in (_JIT_SET_TARGET, _JIT_TARGET_CPU, _JIT_TARGET_FEATURES,
                                             _JIT_VECTOR_WIDTH)]
        except (OSError, AttributeError):
            return None
        fns[1].restype = fns[2].restype = ctypes.c_char_p
        fns[3].restype = ctypes.c_uint32
        fns[0].argtypes = (ctypes.c_char_p, ctypes.c_char_p, ctypes.c_uint32)
        _jit_core, _native_width = fns, int(fns[3]())
    return _jit_core or None


def llvm_width() -> int | None:
    """The LLVM backend's packet width in lanes (None if it cannot be read)."""
    fns = _core() if current().name == "llvm" else None
    return int(fns[3]()) if fns else None


def native_llvm_width() -> int | None:
    """The LLVM backend's packet width as Dr.Jit chose it for this CPU (8 on AVX2, 16 on AVX-512):
    read when the entry points are first loaded, before any :class:`llvm_packet_width` (None on
    CUDA or if unreadable)."""
    return _native_width if current().name == "llvm" and _core() else None


class llvm_packet_width:
    """Context: Dr.Jit LLVM kernels compiled inside use ``width`` lanes (no-op on CUDA, or if the
    entry points are missing). Every kernel a frozen function records must be replayed inside the
    same width, so the simulation evaluates all of its kernels inside this context."""

    def __init__(self, width: int = 16):
        self.width, self._prev = width, None

    def __enter__(self):
        fns = _core() if current().name == "llvm" else None
        if fns:
            prev = int(fns[3]())
            if prev != self.width:
                self._prev = (fns[1](), fns[2](), prev)
                fns[0](self._prev[0], self._prev[1], self.width)
        return self

    def __exit__(self, *exc):
        if self._prev is not None:
            cpu, feat, width = self._prev
            _core()[0](cpu, feat, width)
            self._prev = None
        return False
