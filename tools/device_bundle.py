"""Build .devcarry/: the wheels a GPU machine lent through the `device` tool needs to run
benchmarks/cuda_check.sh, within its 64 MiB carry limit, and the LLVM side of the backend
agreement test (tests/test_backends_agree.py) for a machine without libLLVM.

That machine has Python 3.12, numpy, scipy, PyYAML, rich, pillow, pytest and pytest-xdist but no
Dr.Jit, Mitsuba, pydantic, colour-science, mmh3, fileseq, OpenEXR or meshio, and it cannot
download. This script downloads the versions installed in this environment (./.venv) as manylinux
cp312 wheels and rewrites Mitsuba's 62 MB wheel without what leafpipe does not load: the mono,
spectral and polarized variants, the plugins no leafpipe scene uses, the spectral upsampling table
and the C++ headers. USD, PyAV, OpenColorIO, OIDN and OpenJD stay behind (the tests that need them
are reported as skipped there, tests/conftest.py).

    .venv/bin/python tools/device_bundle.py    # -> .devcarry/*.whl + llvm_agree.npz, prints the sizes

Run it here, then on the device machine (carry: [".devcarry"]): `bash benchmarks/cuda_check.sh`.
"""

from __future__ import annotations

import argparse
import importlib.metadata as md
import os
import shutil
import subprocess
import sys
import tempfile
import zipfile
from pathlib import Path

PACKAGES = ("drjit", "mitsuba", "pydantic", "pydantic_core", "annotated_types", "typing_inspection",
            "mmh3", "colour-science", "fileseq", "OpenEXR", "meshio")
PLATFORMS = ("manylinux_2_28_x86_64", "manylinux_2_27_x86_64", "manylinux_2_17_x86_64",
             "manylinux2014_x86_64", "manylinux_2_5_x86_64", "manylinux1_x86_64")
KEEP_VARIANTS = ("scalar_rgb", "llvm_ad_rgb", "cuda_ad_rgb")
DROP_VARIANT_WORDS = ("mono", "spectral", "polarized")
# The plugins leafpipe's scenes name (render/tracing/mitsuba_scene.py, with the leaves in a shapegroup +
# instance when that pays; the tests' tests/aov_reference.py) and the ones Mitsuba adds by default (film filter, spectra/textures of RGB values, constant/uniform defaults, mesh loaders).
KEEP_PLUGINS = {"path", "perspective", "thinlens", "independent", "hdrfilm", "gaussian", "box",
                "envmap", "sunsky", "constant", "directional", "diffuse", "principledthin", "mask",
                "srgb", "d65", "uniform", "irregular", "regular", "bitmap", "mesh_attribute",
                "rectangle", "obj", "ply", "serialized", "merge", "aov", "shapegroup", "instance"}
LIMIT_MIB = 60          # of the tool's 64 MiB: the repository's tracked files take about 2 MB
ROOT = Path(__file__).resolve().parents[1]


def download(cache: Path) -> list[Path]:
    """The wheels of PACKAGES, at this environment's versions, downloaded into ``cache``."""
    specs = [f"{p}=={md.version(p)}" for p in PACKAGES]
    cmd = [sys.executable, "-m", "pip", "download", "-q", "--no-deps", "--only-binary=:all:",
           "--python-version", "3.12", "--implementation", "cp", "-d", str(cache)]
    for plat in PLATFORMS:
        cmd += ["--platform", plat]
    subprocess.run(cmd + specs, check=True)
    return sorted(cache.glob("*.whl"))


def keep(name: str) -> bool:
    """Whether a file of the Mitsuba wheel is needed by leafpipe."""
    parts = name.split("/")
    if parts[0] != "mitsuba":
        return not name.startswith("share/")
    if len(parts) > 1 and parts[1] in ("include", "cmake"):
        return False
    if name == "mitsuba/data/srgb.coeff":      # spectral upsampling: spectral variants only
        return False
    if len(parts) == 3 and parts[1] == "plugins":
        return parts[2].split(".")[0] in KEEP_PLUGINS
    leaf = parts[-1]
    stem = leaf.split(".")[0]
    if leaf.endswith(".so") and stem.startswith(("scalar_", "llvm_", "cuda_")):
        return stem in KEEP_VARIANTS             # one Python extension per variant
    if leaf.endswith((".pyi",)) and any(w in leaf for w in DROP_VARIANT_WORDS):
        return False
    return True


def trim_mitsuba(src: Path, dst: Path) -> None:
    with zipfile.ZipFile(src) as zin, zipfile.ZipFile(dst, "w", zipfile.ZIP_DEFLATED) as zout:
        for info in zin.infolist():
            if keep(info.filename):
                zout.writestr(info, zin.read(info.filename))


def write_wheel(src: Path, dst: Path) -> None:
    """``dst`` from ``src`` (trimmed if it is Mitsuba's), under a temporary name renamed when
    complete: an interrupted run leaves no partial wheel for the device to unpack."""
    tmp = dst.with_name(dst.name + ".part")
    try:
        if src.name.startswith("mitsuba-"):
            trim_mitsuba(src, tmp)
        else:
            tmp.write_bytes(src.read_bytes())
        tmp.replace(dst)
    finally:
        tmp.unlink(missing_ok=True)


def write_llvm_agreement(out: Path) -> Path:
    """The LLVM results of tests/test_backends_agree.py, stamped with a hash of the sources, at
    ``out``/llvm_agree.npz (the test reads them where the GPU machine has no libLLVM)."""
    path = out / "llvm_agree.npz"
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(filter(None, (str(ROOT), os.environ.get("PYTHONPATH"))))}
    subprocess.run([sys.executable, str(ROOT / "tests" / "test_backends_agree.py"), str(path)], check=True,
                   env=env, cwd=ROOT)
    return path


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", default=".devcarry", help="output folder (git-ignored)")
    args = ap.parse_args(argv)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    shutil.rmtree(out / "cache", ignore_errors=True)   # an older version's downloads: not to be carried
    with tempfile.TemporaryDirectory() as cache:       # outside out/: everything in out/ travels
        try:
            wheels = download(Path(cache))
        except (subprocess.CalledProcessError, md.PackageNotFoundError) as e:
            print(f"device_bundle: could not download the wheels ({e}); run it from the project's "
                  f".venv (make device-bundle) on a machine that reaches PyPI", file=sys.stderr)
            return 1
        for old in out.glob("*.whl"):
            old.unlink()
        for w in wheels:
            write_wheel(w, out / w.name)
    try:
        write_llvm_agreement(out)
    except subprocess.CalledProcessError as e:
        print(f"device_bundle: the LLVM side of the backend agreement test failed ({e})", file=sys.stderr)
        return 1
    carried = sorted(out.glob("*.whl")) + [out / "llvm_agree.npz"]
    total = sum(p.stat().st_size for p in carried)
    for p in carried:
        print(f"{p.stat().st_size / 2**20:7.2f} MiB  {p.name}")
    print(f"{total / 2**20:7.2f} MiB  total in {out}/ (limit {LIMIT_MIB} MiB)")
    if total > LIMIT_MIB * 2**20:
        print(f"device_bundle: {total / 2**20:.1f} MiB is over {LIMIT_MIB} MiB", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    try:
        sys.exit(main())
    except KeyboardInterrupt:
        print("device_bundle: interrupted (no partial wheel left)", file=sys.stderr)
        sys.exit(130)
