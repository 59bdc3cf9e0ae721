"""``leafpipe asset tree``: procedural tree assets (trunk, branches, leaf cards) for shots."""

from __future__ import annotations

import time

from leafpipe.errors import InputError


def cmd_asset_tree(args) -> int:
    from leafpipe.scene.tree import grow_tree, write_tree

    if args.seed < 0:
        raise InputError(f"--seed: must be >= 0 (got {args.seed})")
    t0 = time.perf_counter()
    tree = grow_tree(args.species, args.seed)
    path = write_tree(tree, args.output)
    print(f"wrote {path} ({args.species}, seed {args.seed}: {len(tree.bark)} bark triangles, "
          f"{len(tree.cards)} leaf cards, {time.perf_counter() - t0:.2f} s)")
    return 0


def add_commands(sub) -> None:
    from leafpipe.scene.tree import TREES

    p = sub.add_parser("asset", help="procedural assets", allow_abbrev=False)
    asub = p.add_subparsers(dest="asset_command", metavar="ACTION", required=True)
    q = asub.add_parser("tree", help="a tree (tapered-cylinder trunk and branches, leaf cards at the twig tips)",
                        allow_abbrev=False)
    q.add_argument("--species", required=True, choices=sorted(TREES), help="tree shape and leaf size")
    q.add_argument("--seed", type=int, default=0, help="random seed (same species and seed: same tree)")
    q.add_argument("-o", "--output", required=True, metavar="PATH.ply", help="output mesh (.ply or .obj)")
    q.set_defaults(func=cmd_asset_tree)
