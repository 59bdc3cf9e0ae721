"""A render-farm job, whatever the farm: its values, its chunks and the task contract.

A job is four steps over the shot's frames::

    Cache  (chunked)  leafpipe cache SHOT --frames CHUNK --out CACHEDIR OVERRIDES
    Stitch            leafpipe cache --stitch CACHEDIR --frames FRAMES  (after Cache)
    Render (chunked)  leafpipe render SHOT --frames CHUNK --out RENDERDIR --log-json OVERRIDES
    Preview           leafpipe preview RENDERDIR -o OUTPUTDIR/preview   (after Render)

:class:`FarmJob` holds the values a job format fills in (:meth:`FarmJob.values`, in the order of
:data:`PARAMETERS`), :func:`plan` the chunks, :func:`task_argv` the leafpipe command line of each
task. The task contract: every value is one argv element (``--opt=VALUE``), paths are absolute (no
value can read as an option), a task's :class:`Overrides` hold render overrides only (never paths),
``leafpipe cache`` gets --res/--spp as the equivalent ``-D`` (the same shot and config hash as the
render), and no task passes --force unless asked, so a retried chunk keeps what it completed.
:mod:`leafpipe.farm.openjd` adapts a job to Open Job Description.
"""

from __future__ import annotations

import math
import os
import shlex
import shutil
import sys
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

from leafpipe import __version__
from leafpipe.config.shorthand import shorthand_overrides
from leafpipe.errors import InputError, LeafpipeError
from leafpipe.frames import chunks, format_frame_spec

STEPS = ("Cache", "Stitch", "Render", "Preview")
STAGES = ("cache", "stitch", "render", "preview")
DEFAULT_CHUNK_SIZE = 10
#: The job's values, in the order a job format lists them.
PARAMETERS = ("ShotFile", "Frames", "ChunkSize", "Overrides", "OutputDir", "RenderDir", "CacheDir", "LeafpipeExe")


def plan(frames: list[int], chunk_size: int) -> list[list[int]]:
    """The job's chunks of ``frames`` (at most ``chunk_size`` frames each).

    Each run of consecutive frames of ``n`` frames is cut into ``ceil(n / chunk_size)`` chunks as
    even as they can be (sizes ``n // count`` or one more, the longer ones spread over the run), the
    split OpenJD's ``CONTIGUOUS`` task chunking makes of a range, so the plan is what a bundle's
    tasks run (10 frames in chunks of 4: 4, 3, 3, not 4, 4, 2); a chunk never spans a gap (a strided
    spec like ``1001:1010x2`` gives one-frame chunks).
    """
    out: list[list[int]] = []
    for run in chunks(frames, None):
        count = -(-len(run) // chunk_size) if chunk_size >= 1 else 1
        small, extra = divmod(len(run), count)
        sizes = [small] * count
        for i in range(extra):
            sizes[(i * count) // extra] += 1
        start = 0
        for size in sizes:
            out.append(run[start:start + size])
            start += size
    return out


@dataclass(frozen=True)
class Overrides:
    """The render overrides a job passes to its Cache and Render tasks (nothing else may be there)."""

    res: str | None = None           # WxH
    spp: int | None = None
    leaves: int | None = None
    defines: tuple[str, ...] = ()    # KEY.PATH=VALUE
    backend: str | None = None
    force: bool = False

    def argv(self) -> list[str]:
        """As argv elements, one value per element (``--res=32x18``, ``-Dk=v``)."""
        out = [f"--res={self.res}"] if self.res is not None else []
        out += [f"--spp={self.spp}"] if self.spp is not None else []
        out += [f"--leaves={self.leaves}"] if self.leaves is not None else []
        out += [f"-D{d}" for d in self.defines]       # attached form: a value starting with '-' stays a value
        out += [f"--backend={self.backend}"] if self.backend is not None else []
        return out + (["--force"] if self.force else [])

    def cache_argv(self) -> list[str]:
        """For ``leafpipe cache``, which has no --res/--spp: they become the equivalent
        ``-D render.resolution=[W, H]`` / ``-D render.spp=N`` (after the user's -D, as in the
        render), so the cache sees the same shot (and config hash) as the render."""
        render_d = shorthand_overrides(res=self.res, spp=self.spp)
        return Overrides(leaves=self.leaves, defines=(*self.defines, *render_d), backend=self.backend,
                         force=self.force).argv()

    def text(self) -> str:
        """The job's ``Overrides`` value: the argv elements as POSIX shell words."""
        return shlex.join(self.argv())


@dataclass(frozen=True)
class FarmJob:
    """One shot's job: what the tasks run on and where they write."""

    shot_name: str
    shot_file: Path
    frames: list[int]
    chunk_size: int
    overrides: Overrides
    output_dir: Path
    render_dir: Path
    cache_dir: Path
    leafpipe_exe: Path
    config_hash: str = ""
    version: str = field(default=__version__)
    #: step name -> the memory (MiB) a worker needs to run its tasks (:func:`worker_memory_mib`);
    #: a step not named has no requirement
    memory_mib: dict[str, int] = field(default_factory=dict)

    def values(self) -> dict[str, object]:
        """The job's parameter values by name (:data:`PARAMETERS`); frames as ``1001-1072,1080``."""
        return {"ShotFile": str(self.shot_file), "Frames": format_frame_spec(self.frames, range_sep="-"),
                "ChunkSize": self.chunk_size, "Overrides": self.overrides.text(),
                "OutputDir": str(self.output_dir), "RenderDir": str(self.render_dir),
                "CacheDir": str(self.cache_dir), "LeafpipeExe": str(self.leafpipe_exe)}

    def chunks(self) -> list[list[int]]:
        return plan(self.frames, self.chunk_size)

    def description(self) -> str:
        return (f"leafpipe {self.version}: shot {self.shot_name}, frames {self.values()['Frames']}, "
                f"{len(self.chunks())} chunks of <= {self.chunk_size}, config sha256 {self.config_hash[:16]}")


def farm_job(shot_name: str, shot_file: str | os.PathLike, frames: list[int], *, chunk_size: int = DEFAULT_CHUNK_SIZE,
             overrides: Overrides | None = None, output_dir: str | os.PathLike | None = None,
             render_dir: str | os.PathLike | None = None, cache_dir: str | os.PathLike | None = None,
             leafpipe_exe: str | os.PathLike | None = None, config_hash: str = "",
             memory_mib: dict[str, int] | None = None) -> FarmJob:
    """A :class:`FarmJob` with absolute paths and the default folders: ``./farm_out/<shot>``, its
    ``render/`` and ``cache/``, and this installation's leafpipe (:func:`default_leafpipe_exe`);
    ``memory_mib``: see :attr:`FarmJob.memory_mib`."""
    out = Path(output_dir or Path("farm_out") / shot_name).absolute()
    return FarmJob(shot_name=shot_name, shot_file=Path(shot_file).absolute(), frames=list(frames),
                   chunk_size=chunk_size, overrides=overrides or Overrides(), output_dir=out,
                   render_dir=Path(render_dir).absolute() if render_dir else out / "render",
                   cache_dir=Path(cache_dir).absolute() if cache_dir else out / "cache",
                   leafpipe_exe=Path(leafpipe_exe).absolute() if leafpipe_exe else default_leafpipe_exe(),
                   config_hash=config_hash, memory_mib=dict(memory_mib or {}))


#: the steps whose tasks' memory is estimated (:mod:`leafpipe.config.resources`), by workload;
#: Preview (PNGs of the EXRs) has no measured figure and no requirement
STEP_WORKLOADS = {"Cache": "simulate", "Stitch": "simulate", "Render": "render"}


def worker_memory_mib(need_bytes: int, share: float = 0.8) -> int:
    """The worker memory (MiB, rounded up) in which ``need_bytes`` fits in ``share`` of it: what the
    memory check (:func:`leafpipe.config.resources.check_resources`) asks of a machine."""
    return math.ceil(need_bytes / share / 2**20)


def default_leafpipe_exe() -> Path:
    """The ``leafpipe`` executable of this installation (absolute)."""
    candidates = [Path(sys.executable).parent / "leafpipe"]
    if Path(sys.argv[0]).name == "leafpipe":
        candidates.append(Path(sys.argv[0]))
    found = shutil.which("leafpipe")
    if found:
        candidates.append(Path(found))
    for c in candidates:
        if c.is_file() and os.access(c, os.X_OK):
            return c.absolute()
    raise LeafpipeError("cannot find the leafpipe executable (pass --leafpipe-exe PATH)")


def task_argv(stage: str, *, shot: str | None = None, out: str | None = None, chunk: Sequence[int] | None = None,
              overrides: Overrides | None = None, cache_dir: str | None = None,
              render_dir: str | None = None) -> list[str]:
    """The leafpipe command line (after ``leafpipe``) a task of ``stage`` runs, one value per element.

    Args:
        stage: ``cache``, ``render`` (chunked: ``chunk`` is the task's frames), ``stitch``
            (``chunk``: the job's frames, the root covers exactly them) or ``preview``.

    Paths are made absolute so no value can start with ``-`` and read as an option. Render tasks
    pass ``--log-json``; cache tasks get --res/--spp as -D. Only an explicit --force re-does complete
    outputs.

    Raises:
        InputError: an unknown stage, or a value the stage needs is missing (named).
    """
    def need(name, value):
        if not value:
            raise InputError(f"farm task {stage}: --{name} is required")
        return os.path.abspath(value)

    overrides = overrides or Overrides()
    if stage in ("cache", "render"):
        if not chunk:
            raise InputError(f"farm task {stage}: --chunk is required")
        argv = [stage, need("shot", shot), f"--frames={format_frame_spec(list(chunk))}", f"--out={need('out', out)}"]
        if stage == "cache":
            # no --force by default: a retried chunk skips its complete clip layers
            return argv + overrides.cache_argv()
        # no --force by default: a retried chunk skips the frames it completed before it failed;
        # --log-json: one JSON line of stage timings per frame, into the task log
        return argv + ["--log-json"] + overrides.argv()
    if stage == "stitch":   # the root covers exactly the job's frames (chunk: the job's Frames)
        spec = [f"--frames={format_frame_spec(list(chunk))}"] if chunk else []
        return ["cache", "--stitch", need("cache-dir", cache_dir), *spec]
    if stage == "preview":
        return ["preview", need("render-dir", render_dir), "-o", need("out", out)]
    raise InputError(f"farm task: unknown stage {stage!r} (expected cache, stitch, render or preview)")
