"""Console entry points. Each command dispatches to the module that owns it, imported lazily
so that ``pdpp-data sim`` never pays for torch-heavy or ROS imports it does not use."""

from __future__ import annotations

import importlib
import sys
from collections.abc import Callable, Sequence

# command -> {subcommand: "module:function"}; a function takes argv (list[str]) and returns an exit code.
SUBCOMMANDS: dict[str, dict[str, str]] = {
    "pdpp-data": {
        "sim": "pdpp_ros.sim.cli:data_sim_main",
        "dlp": "pdpp_ros.datasets.cli:data_dlp_main",
        "ind": "pdpp_ros.datasets.cli:data_ind_main",
    },
    "pdpp-bag": {
        "sim": "pdpp_ros.sim.cli:bag_sim_main",
        "dlp": "pdpp_ros.datasets.cli:bag_dlp_main",
        "ind": "pdpp_ros.datasets.cli:bag_ind_main",
    },
    "pdpp-train": {
        "stage1": "pdpp_ros.train.cli:stage1_main",
        "stage2": "pdpp_ros.train.cli:stage2_main",
        "denoiser": "pdpp_ros.train.cli:denoiser_main",
    },
}


def _load(target: str) -> Callable[[list[str]], int]:
    module, func = target.split(":")
    return getattr(importlib.import_module(module), func)


def _dispatch(command: str, argv: Sequence[str] | None) -> int:
    args = list(sys.argv[1:] if argv is None else argv)
    table = SUBCOMMANDS[command]
    usage = f"usage: {command} {{{','.join(table)}}} [options]   ({command} SUB --help for more)"
    if args and args[0] in ("-h", "--help"):
        print(usage)
        return 0
    if not args or args[0] not in table:
        print(usage, file=sys.stderr)
        print(
            f"{command}: " + (f"unknown subcommand {args[0]!r}" if args else "a subcommand is required"),
            file=sys.stderr,
        )
        return 2
    return int(_load(table[args[0]])(args[1:]) or 0)


def _single(target: str, argv: Sequence[str] | None) -> int:
    return int(_load(target)(list(sys.argv[1:] if argv is None else argv)) or 0)


def data_main(argv: Sequence[str] | None = None) -> int:
    return _dispatch("pdpp-data", argv)


def bag_main(argv: Sequence[str] | None = None) -> int:
    return _dispatch("pdpp-bag", argv)


def train_main(argv: Sequence[str] | None = None) -> int:
    return _dispatch("pdpp-train", argv)


def eval_main(argv: Sequence[str] | None = None) -> int:
    return _single("pdpp_ros.evaluate.cli:eval_main", argv)


def replay_main(argv: Sequence[str] | None = None) -> int:
    return _single("pdpp_ros.ros.replay:replay_main", argv)


def predictor_main(argv: Sequence[str] | None = None) -> int:
    return _single("pdpp_ros.ros.node:main", argv)
