"""``leafpipe asset tree``: procedural tree assets (trunk, branches, leaf cards) for shots."""

from __future__ import annotations

import time

from leafpipe.errors import InputError

MAX_DEPTH = 8      # 3 children a generation: 3^8 = 6561 twigs, about 1 s and 0.6 M triangles


def cmd_asset_tree(args) -> int:
    from leafpipe.scene.tree import MAX_CARDS, TREES, card_count, grow_tree, write_tree

    if args.seed < 0:
        raise InputError(f"--seed: must be >= 0 (got {args.seed})")
    if args.depth is not None and not 1 <= args.depth <= MAX_DEPTH:
        raise InputError(f"--depth: must be 1..{MAX_DEPTH} (got {args.depth})")
    if args.leaves_per_tip is not None and not 0 <= args.leaves_per_tip <= 1000:
        raise InputError(f"--leaves-per-tip: must be 0..1000 (got {args.leaves_per_tip})")
    cards = card_count(args.species, args.depth, args.leaves_per_tip)
    if cards > MAX_CARDS:    # each option within its bounds, their product not
        sp = TREES[args.species]
        depth = sp.depth if args.depth is None else args.depth
        per_tip = sp.leaves_per_tip if args.leaves_per_tip is None else args.leaves_per_tip
        raise InputError(f"--depth {depth} and --leaves-per-tip {per_tip}: the {args.species} would have {cards} leaf "
                         f"cards ({sp.children}^{depth} twigs x {per_tip}), more than {MAX_CARDS}")
    t0 = time.perf_counter()
    tree = grow_tree(args.species, args.seed, depth=args.depth, leaves_per_tip=args.leaves_per_tip)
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
    q.add_argument("--depth", type=int, metavar="N", help="branch generations (default: the species'; "
                   "each adds a generation of twigs)")
    q.add_argument("--leaves-per-tip", type=int, metavar="N", help="leaf cards per twig (default: the species')")
    q.add_argument("-o", "--output", required=True, metavar="PATH.ply", help="output mesh (.ply or .obj)")
    q.set_defaults(func=cmd_asset_tree)
