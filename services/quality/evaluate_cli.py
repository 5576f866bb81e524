"""``graspq evaluate FILE|-``: grasp descriptions as JSON in, quality measures as JSON out."""

from __future__ import annotations

import argparse
import json
import sys
from typing import Any

from .core.evaluate import GraspInputError, evaluate, parse_measures


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="graspq evaluate",
        description="Evaluate Q_LRW and Q'_LRW of grasp descriptions (a JSON object or a list of them).",
    )
    parser.add_argument("file", metavar="FILE", help="JSON file, or - for standard input")
    parser.add_argument(
        "--measures",
        default="",
        help="comma-separated extra measures: sigma_min,volume,isotropy",
    )
    parser.add_argument("--indent", type=int, default=2, metavar="N", help="JSON indent (default 2)")
    return parser


def _fail(message: str) -> int:
    print(f"graspq evaluate: {message}", file=sys.stderr)
    return 2


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    if args.indent < 0:
        return _fail("--indent: must be >= 0")
    names = [s.strip() for s in args.measures.split(",") if s.strip()]
    try:
        measures = parse_measures(names, "--measures")
    except GraspInputError as exc:
        return _fail(str(exc))
    try:
        if args.file == "-":
            text = sys.stdin.read()
        else:
            with open(args.file, encoding="utf-8") as fh:
                text = fh.read()
    except OSError as exc:
        return _fail(f"{args.file}: cannot read ({exc.strerror or exc})")
    try:
        data: Any = json.loads(text)
    except json.JSONDecodeError as exc:
        return _fail(f"{args.file}: not valid JSON ({exc.msg} at line {exc.lineno} column {exc.colno})")
    try:
        if isinstance(data, list):
            out: Any = []
            for i, grasp in enumerate(data):
                try:
                    out.append(evaluate(grasp, measures))
                except GraspInputError as exc:
                    raise GraspInputError(f"[{i}].{exc.field}", str(exc).split(": ", 1)[1]) from exc
        else:
            out = evaluate(data, measures)
    except GraspInputError as exc:
        return _fail(str(exc))
    print(json.dumps(out, indent=args.indent or None))
    return 0


if __name__ == "__main__":
    sys.exit(main())
