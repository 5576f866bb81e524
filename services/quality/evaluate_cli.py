"""``graspq evaluate FILE|-``: grasp descriptions as JSON in, quality measures as JSON out.

With ``--jsonl`` (or a ``.jsonl`` file) the input is JSON Lines, one grasp per line, and each
result is written as its line is read: a planner can pipe thousands of candidates through one
process. A bad line gives ``{"line": N, "error": "..."}`` in its place (and the same sentence on
stderr); the other lines are still scored, and the exit code is 1.
"""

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
    parser.add_argument(
        "--jsonl", action="store_true", help="JSON Lines in and out, one grasp per line (default for *.jsonl)"
    )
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
    if args.jsonl or args.file.endswith(".jsonl"):
        return _stream(args.file, measures)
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


def _stream(path: str, measures: Any) -> int:
    """One result line per input line, written as it goes; blank lines are skipped."""
    bad = 0
    try:
        lines = sys.stdin if path == "-" else open(path, encoding="utf-8")  # noqa: SIM115 (closed below)
    except OSError as exc:
        return _fail(f"{path}: cannot read ({exc.strerror or exc})")
    try:
        for number, line in enumerate(lines, 1):
            if not line.strip():
                continue
            error = None
            try:
                out: Any = evaluate(json.loads(line), measures)
            except json.JSONDecodeError as exc:
                error = f"line {number}: not valid JSON ({exc.msg} at column {exc.colno})"
            except GraspInputError as exc:
                error = f"line {number}: {exc}"
            if error is not None:
                bad += 1
                out = {"line": number, "error": error}
                print(f"graspq evaluate: {error}", file=sys.stderr)
            print(json.dumps(out), flush=True)
    except UnicodeDecodeError as exc:
        return _fail(f"{path}: not UTF-8 text ({exc.reason})")
    finally:
        if lines is not sys.stdin:
            lines.close()
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
