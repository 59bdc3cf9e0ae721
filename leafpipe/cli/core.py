"""``leafpipe validate``, ``docs``, ``dataset build|info`` and ``features``."""

from __future__ import annotations

import json
import sys
from pathlib import Path

from leafpipe.cli.options import init, load, shot_options
from leafpipe.errors import LeafpipeError


def cmd_validate(args) -> int:
    """The pre-flight: the shot, every file it names, and the memory of the machine it runs on."""
    # 1. the shot (schema, geometry, memory)
    loaded = load(args)
    shot = loaded.shot
    # 2. the files it names: dataset, environment map, set meshes (missing, unreadable or corrupt)
    init(args, loaded)
    from leafpipe.motion.dataset import load_shot_dataset
    from leafpipe.render.tracing.mitsuba_scene import check_assets

    load_shot_dataset(shot.simulation.dataset, loaded.base_dir)
    check_assets(loaded)
    from leafpipe.scene.setpieces import inward_mesh_warnings

    for line in inward_mesh_warnings(loaded):          # renders, but a one-sided renderer shows it black
        print(f"leafpipe: warning: {line}", file=sys.stderr)
    # 3. the summary
    from leafpipe.config import memory_estimate_bytes
    from leafpipe.config.resources import asset_bytes

    assets = asset_bytes(loaded)
    mib = {w: memory_estimate_bytes(shot, workload=w, assets=assets) / 2**20 for w in ("render", "simulate")}
    print(f"{args.shot}: ok (shot {shot.name!r}, frames {shot.frames.start}:{shot.frames.end} at "
          f"{shot.frames.rate} fps, {shot.leaves.count} leaves, ~{mib['render']:.0f} MiB to render, "
          f"~{mib['simulate']:.0f} MiB to simulate or cache)")
    return 0


def cmd_docs(args) -> int:
    from leafpipe.atomic import atomic_output
    from leafpipe.config.reference import generate

    text = generate()
    if args.check:
        current = Path(args.out).read_text() if Path(args.out).exists() else ""
        if current != text:
            raise LeafpipeError(f"{args.out} is out of date: run `leafpipe docs --out {args.out}`")
        print(f"{args.out}: up to date")
        return 0
    with atomic_output(args.out) as tmp:
        tmp.write_text(text)
    print(f"wrote {args.out}")
    return 0


def cmd_dataset_build(args) -> int:
    from leafpipe.motion.dataset import build_command

    out = build_command(Path(args.out))
    print(f"wrote {out}")
    return 0


def cmd_dataset_info(args) -> int:
    from leafpipe.motion.dataset import PRIMITIVES, load_dataset

    ds = load_dataset(args.path)
    print(json.dumps({"version": ds.version, "rate_hz": ds.rate_hz, "primitives": list(PRIMITIVES),
                      "variants": int(ds.samples.shape[1]), "samples": int(ds.samples.shape[2]),
                      "record_duration_s": ds.record_duration_s}, indent=2))
    return 0


def cmd_features(args) -> int:
    loaded = load(args, "features")
    init(args, loaded)
    import numpy as np

    from leafpipe.motion.dataset import load_shot_dataset
    from leafpipe.motion.features import compute_features

    shot = loaded.shot
    ds = load_shot_dataset(shot.simulation.dataset, loaded.base_dir)
    feats = compute_features(shot.seed, np.arange(shot.leaves.count, dtype=np.uint32), shot.features,
                             n_variants=int(ds.samples.shape[1]))
    feats.to_npz(args.output)
    print(f"wrote {args.output} ({shot.leaves.count} leaves)")
    return 0


def add_commands(sub) -> None:
    p = sub.add_parser("validate", help="check a shot file", allow_abbrev=False)
    shot_options(p)
    p.set_defaults(func=cmd_validate)

    p = sub.add_parser("docs", help="generate the shot-config reference", allow_abbrev=False)
    p.add_argument("--out", default="docs/config-reference.md", help="output Markdown file")
    p.add_argument("--check", action="store_true", help="fail if the file is out of date instead of writing")
    p.set_defaults(func=cmd_docs)

    p = sub.add_parser("dataset", help="primitive-motion dataset", allow_abbrev=False)
    dsub = p.add_subparsers(dest="dataset_command", metavar="ACTION", required=True)
    q = dsub.add_parser("build", help="generate the six-primitive motion dataset", allow_abbrev=False)
    q.add_argument("--out", default="dataset", help="output directory (default: dataset/)")
    q.set_defaults(func=cmd_dataset_build)
    q = dsub.add_parser("info", help="describe a dataset file", allow_abbrev=False)
    q.add_argument("path", nargs="?", default=None, help="dataset file (default: the shipped one)")
    q.set_defaults(func=cmd_dataset_info)

    p = sub.add_parser("features", help="write per-leaf trajectory features", allow_abbrev=False)
    shot_options(p)
    p.add_argument("-o", "--output", required=True, help="output .npz")
    p.set_defaults(func=cmd_features)
