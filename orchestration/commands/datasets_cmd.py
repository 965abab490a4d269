"""``marepo datasets validate PATH``: check a dataset or scene and list every problem as ``file:line: message``."""

from __future__ import annotations

import json
import sys


def register(subparsers) -> None:
    from orchestration.cli import HelpFormatter
    parser = subparsers.add_parser("datasets", help="dataset tools (validation)", formatter_class=HelpFormatter)
    sub = parser.add_subparsers(dest="datasets_command", metavar="ACTION", required=True)
    validate = sub.add_parser("validate", help="check a dataset root or one scene; exit code 1 on problems",
                              formatter_class=HelpFormatter)
    validate.add_argument("path", help="dataset root or scene folder")
    validate.add_argument("--layout", choices=["mapfree", "dsac"], default=None, help="layout (default: detect)")
    validate.add_argument("--json", action="store_true", help="print a JSON report instead of one line per problem")
    validate.set_defaults(func=_validate)


def _validate(args) -> int:
    from marepo.datasets.validate import validate_dataset
    problems = validate_dataset(args.path, args.layout)
    if args.json:
        print(json.dumps({"path": args.path, "ok": not problems, "problems": [p.to_dict() for p in problems]},
                         indent=2))
    else:
        for problem in problems:
            print(problem)
        print(f"{args.path}: {'OK' if not problems else f'{len(problems)} problem(s)'}", file=sys.stderr)
    return 1 if problems else 0
