"""Dump the command line's surface (every parser's actions and help text) as JSON-ready data.

``python tests/cli_surface.py OUT.json`` writes it; ``test_cli_surface`` compares the current
parser against ``tests/data/cli_surface.json``, made from the parser before the jobs layer
(issue 33), so a refactor cannot change an option, a default, a choice or a help line.
"""

from __future__ import annotations

import argparse
import json
import os
import sys


def _action(a: argparse.Action) -> dict:
    return {
        "kind": type(a).__name__,
        "option_strings": list(a.option_strings),
        "dest": a.dest,
        "nargs": a.nargs,
        "const": repr(a.const),
        "default": repr(a.default),
        "type": getattr(a.type, "__name__", repr(a.type)),
        "choices": None if a.choices is None or isinstance(a.choices, dict) else list(a.choices),
        "required": a.required,
        "help": a.help,
        "metavar": a.metavar,
    }


def surface() -> dict:
    os.environ["COLUMNS"] = "120"  # help text wraps at the terminal's width
    from humanfield.cli.main import build_parser

    out: dict = {}

    def walk(name: str, p: argparse.ArgumentParser) -> None:
        out[name] = {"help": p.format_help(), "actions": [_action(a) for a in p._actions if not isinstance(a, argparse._SubParsersAction)]}
        for a in p._actions:
            if isinstance(a, argparse._SubParsersAction):
                for sub_name, sub in a.choices.items():
                    walk(f"{name} {sub_name}", sub)

    walk("humanfield", build_parser())
    return out


if __name__ == "__main__":
    with open(sys.argv[1], "w") as f:
        json.dump(surface(), f, indent=1, sort_keys=True)
