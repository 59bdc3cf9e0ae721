"""Fingerprint leafpipe outputs: sha256 of every EXR channel, npz array and USD attribute sample.

Used to show that a refactor keeps outputs bit-identical: run ``tools/fingerprint.sh OUT`` before
and after and ``diff`` the two listings. Usage: ``python tools/fingerprint.py DIR`` prints one line
per (file, channel/array/attribute@time) with its sha256, sorted.
"""

from __future__ import annotations

import hashlib
import sys
from pathlib import Path

import numpy as np


def _h(a) -> str:
    a = np.ascontiguousarray(np.asarray(a))
    return hashlib.sha256(a.dtype.str.encode() + str(a.shape).encode() + a.tobytes()).hexdigest()[:16]


def _exr(path: Path):
    import OpenEXR
    with OpenEXR.File(str(path), separate_channels=True) as f:
        for i, part in enumerate(f.parts):
            for name, ch in part.channels.items():
                yield f"{path.name}[{i}]:{name}", _h(ch.pixels)


def _npz(path: Path):
    with np.load(path) as z:
        for k in sorted(z.files):
            yield f"{path.name}:{k}", _h(z[k])


def _usd(path: Path):
    from pxr import Usd
    layer_stage = Usd.Stage.Open(str(path), load=Usd.Stage.LoadNone) if False else Usd.Stage.Open(str(path))
    for prim in layer_stage.Traverse():
        for attr in prim.GetAttributes():
            times = attr.GetTimeSamples() or [None]
            for t in times:
                v = attr.Get() if t is None else attr.Get(t)
                if v is None:
                    continue
                try:
                    arr = np.asarray(v)
                    digest = _h(arr) if arr.dtype != object else hashlib.sha256(str(v).encode()).hexdigest()[:16]
                except Exception:
                    digest = hashlib.sha256(str(v).encode()).hexdigest()[:16]
                yield f"{path.name}:{attr.GetPath()}@{t}", digest


def main(root: str) -> None:
    rows = []
    for p in sorted(Path(root).rglob("*")):
        if p.suffix == ".exr":
            rows += _exr(p)
        elif p.suffix == ".npz":
            rows += _npz(p)
        elif p.suffix in (".usdc", ".usda", ".usd"):
            rows += _usd(p)
    for k, v in sorted(rows):
        print(k, v)


if __name__ == "__main__":
    main(sys.argv[1])
