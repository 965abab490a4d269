"""``marepo pretrain-encoder CONFIG [--out PATH]``: pretrain the ACE encoder on synthetic scenes.

Renders the preset's ``pretrain.synth`` scenes into ``pretrain.dataset`` (complete scenes are skipped),
trains one shared encoder with one head per scene (:mod:`marepo.ace.pretrain`) and writes the encoder
in the official key format to ``--out`` (default ``pretrain.out``). Point ``encoder.path`` at it.
"""

from __future__ import annotations

import sys

from marepo.config import ConfigError


def register(subparsers) -> None:
    from orchestration.cli import HelpFormatter
    from orchestration.commands.config_cmd import add_config_args
    parser = subparsers.add_parser("pretrain-encoder", help="pretrain the ACE encoder on synthetic scenes",
                                   formatter_class=HelpFormatter, description=__doc__)
    add_config_args(parser)
    parser.add_argument("--out", help="where to write the encoder (default: pretrain.out of the config)")
    parser.add_argument("--device", default="auto", help="auto, cpu, cuda or cuda:N")
    parser.set_defaults(func=_run)


def _run(args) -> int:
    from marepo.ace.pretrain import run
    from marepo.device import pick_device
    from pipelines.config import load_config
    try:
        cfg = load_config(args.config, args.overrides)
        device = pick_device(args.device)
    except (ConfigError, ValueError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    print(run(cfg.pretrain, args.out, device))
    return 0
