"""``needlerig states``: print the procedure's state machine as a Mermaid state diagram."""
from __future__ import annotations

import argparse


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--markdown", action="store_true",
                        help="wrap the diagram in a ```mermaid fence (for the README)")
    parser.add_argument("--no-guards", action="store_true", help="omit the guard names from the edge labels")


def run(args: argparse.Namespace) -> int:
    from dataclasses import replace

    from needlerig.procedure.states import PROCEDURE_TRANSITIONS as TRANSITIONS
    from needlerig.procedure.states import to_mermaid

    table = tuple(replace(spec, guards=()) for spec in TRANSITIONS) if args.no_guards else TRANSITIONS
    text = to_mermaid(table)
    if args.markdown:
        text = "```mermaid\n" + text + "```\n"
    print(text, end="")
    return 0
