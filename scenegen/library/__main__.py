"""Command line of the furniture library: generate, check, catalogue (see docs/objects.md)."""
from __future__ import annotations

import argparse
import sys

from scenegen.library.split import SPLITS, list_split, split_of_seed, styles_of


def get_args_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m scenegen.library", description=__doc__)
    sub = p.add_subparsers(dest="command", required=True)
    g = sub.add_parser("generate", help="write procedural chairs/tables as object folders")
    g.add_argument("--out", required=True, help="folder to write object folders into")
    g.add_argument("--class", dest="cls", choices=("chair", "table"), help="only this class")
    g.add_argument("--style", help="only this style (see docs/objects.md)")
    g.add_argument("--split", choices=tuple(SPLITS), help="draw seeds from this split (default train)")
    g.add_argument("--count", type=int, help="number of objects (default: one per selected style)")
    g.add_argument("--seed", type=int, help="first seed: seeds seed, seed+1, ... for every selected style")
    g.add_argument("--no-resume", action="store_true", help="rewrite folders that already exist")
    c = sub.add_parser("check", help="validate object folders and draw their keypoints")
    c.add_argument("objdirs", nargs="+", metavar="OBJDIR")
    c.add_argument("--png", help="output PNG (default OBJDIR/check.png; with several folders "
                                 "the folder name is appended to the file name)")
    k = sub.add_parser("catalogue", help="write the committed catalogue and its catalogue.json")
    k.add_argument("--out", default="assets/objects")
    k.add_argument("--per-style", type=int, default=1, help="instances per style and split")
    k.add_argument("--no-resume", action="store_true")
    return p


def select_instances(cls, style, split, count, seed) -> list[tuple[str, str, int]]:
    """The (class, style, seed) instances a `generate` call asks for.

    Without --seed: the first `count` instances of the split (default train), interleaved
    over the selected styles. With --seed N: seeds N, N+1, ... for every selected style in
    turn; each seed must lie in --split when one is given.
    """
    pairs = styles_of(cls, style)
    n = len(pairs) if count is None else count
    if n < 1:
        raise ValueError("--count must be at least 1")
    if seed is None:
        return list_split(split or "train", cls, style, n)
    out = [(*pairs[i % len(pairs)], seed + i // len(pairs)) for i in range(n)]
    for _, _, s in out:
        if split_of_seed(s) != (split or split_of_seed(s)):
            raise ValueError(f"--seed {s} is not in split {split} (seeds {SPLITS[split].start}-{SPLITS[split].stop - 1})")
    return out


def main(argv=None) -> int:
    args = get_args_parser().parse_args(argv)
    try:
        if args.command == "generate":
            from scenegen.library.catalogue import generate

            instances = select_instances(args.cls, args.style, args.split, args.count, args.seed)
            for folder in generate(args.out, instances, resume=not args.no_resume):
                print(folder)
            return 0
        if args.command == "catalogue":
            from scenegen.library.catalogue import write_catalogue

            print(write_catalogue(args.out, args.per_style, resume=not args.no_resume))
            return 0
        from scenegen.library.check import run_check

        return run_check(args.objdirs, args.png)
    except ValueError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
