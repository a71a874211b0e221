"""`scenegen` command line: one entry point for the generator's three commands.

    scenegen dataset ...     render, merge and validate keypoint datasets (python -m scenegen.dataset)
    scenegen recording ...   render multi-camera RGB-D recordings (python -m scenegen.recording)
    scenegen library ...     generate, check and catalogue object folders (python -m scenegen.library)

Each command's arguments are its module's (its usage line names the module); `scenegen COMMAND
--help` shows them. The module is imported only once its command is chosen, and none of them
imports Blender (bpy) before it renders, so `--help` and the library's commands work where bpy
is not installed.
"""
from __future__ import annotations

import argparse
import importlib
import sys

# command -> (module with main(argv), one-line help)
COMMANDS = {
    "dataset": ("scenegen.dataset", "render, merge and validate keypoint datasets"),
    "recording": ("scenegen.recording", "render multi-camera RGB-D recordings in the BEHAVE layout"),
    "library": ("scenegen.library.__main__", "generate, check and catalogue object folders"),
}


def parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="scenegen", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = ap.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for name, (_, help_text) in COMMANDS.items():
        # Listed for `scenegen --help` only: main() hands the command's arguments to its own parser.
        sub.add_parser(name, help=help_text, add_help=False)
    return ap


def main(argv=None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] not in COMMANDS:
        parser().parse_args(argv)  # --help, or a usage error naming the commands
        return 2
    name, rest = argv[0], argv[1:]
    rc = importlib.import_module(COMMANDS[name][0]).main(rest)
    return int(rc or 0)


if __name__ == "__main__":
    sys.exit(main())
