"""``marepo pretrain-encoder CONFIG [--out PATH]``: pretrain the ACE encoder on synthetic scenes.

Renders the preset's ``pretrain.synth`` scenes into ``pretrain.dataset`` (complete scenes are skipped),
trains one shared encoder with one head per scene (:mod:`marepo.ace.pretrain`) and writes the encoder
in the official key format to ``--out`` (default ``pretrain.out``). Point ``encoder.path`` at it.
"""

from __future__ import annotations

from orchestration.cli_args import HelpFormatter, add_config_args, user_errors


def register(subparsers) -> None:
    parser = subparsers.add_parser("pretrain-encoder", help="pretrain the ACE encoder on synthetic scenes",
                                   formatter_class=HelpFormatter, description=__doc__)
    add_config_args(parser)
    parser.add_argument("--out", help="where to write the encoder (default: pretrain.out of the config)")
    parser.add_argument("--device", default="auto", help="auto, cpu, cuda or cuda:N")
    parser.set_defaults(func=_run)


def _run(args) -> int:
    # Imported when the command runs, not for --help: pretraining and the configs load torch.
    from marepo.ace.pretrain import run
    from marepo.device import pick_device
    from pipelines.config import load_config
    with user_errors(ValueError):  # a bad config (ConfigError) or --device
        cfg = load_config(args.config, args.overrides)
        device = pick_device(args.device)
    print(run(cfg.pretrain, args.out, device))
    return 0
