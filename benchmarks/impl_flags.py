"""The model's implementation switches as benchmark flags, in one table: `ModelConfig` fields that change
no number beyond summation order (how 3D convs, the push frame's crop turn and eq. 4's shifted crops run), which bench_train.py,
bench_mpc.py and profile_step.py add, apply and record alike, and check_speed.py passes back to re-run a
recorded result.

    add_flags(parser, CONV)            # --pad-channels --conv-impl --fold-s2 --conv-stride2 --turn-impl --scene-blocks
                                       # --crop-impl
                                       # (ALL: + --shift-impl)
    model_fields(args, CONV)           # -> {'conv_pad_channels': 0, 'conv_impl_gpu': 'fold', ...}
    record(args, CONV)                 # -> {'pad_channels': 0, 'conv_impl': 'fold', ...}: a result's keys
    FLAGS                              # result key -> flag, for re-running a result

No JAX here: a script parses its flags before it imports jax (JAX_PLATFORMS is read at import), so the
choices and defaults are written out; tests/test_benchmark_impl_flags.py holds them to gphys_jax's.
"""
from __future__ import annotations

import argparse
import dataclasses

__all__ = ["Switch", "SWITCHES", "CONV", "ALL", "FLAGS", "add_flags", "model_fields", "record"]


@dataclasses.dataclass(frozen=True)
class Switch:
    """One switch: its flag, the ModelConfig field it sets, that field's default, its values (None: any
    int >= 0, or 0 / 1 for a bool field) and the flag's help."""
    flag: str
    field: str
    default: object
    choices: tuple | None
    help: str


# result key (what a result JSON calls it) -> switch
SWITCHES = {
    "pad_channels": Switch("--pad-channels", "conv_pad_channels", 0, None,
                           "model.conv_pad_channels (3D conv inputs zero-padded to a multiple of it)"),
    "conv_impl": Switch("--conv-impl", "conv_impl_gpu", "fold", ("fold", "fold-all", "xla"),
                        "model.conv_impl_gpu, how 3^3 convs run off the CPU: 'fold' (default: F >= "
                        "nets.FOLD_MIN_FEATURES), 'fold-all' (every conv) or 'xla'"),
    "fold_s2": Switch("--fold-s2", "conv_fold_s2", "auto", ("auto", "stack", "pair"),
                      "model.conv_fold_s2: how a folded conv lays out a stride-2 x axis"),
    "conv_stride2": Switch("--conv-stride2", "conv_stride2", "auto", ("auto", "default", "s2d-small", "s2d"),
                           "model.conv_stride2: 3^3 stride-2 convs as space-to-depth + one matmul ('s2d': all; "
                           "'s2d-small': those with F < nets.FOLD_MIN_FEATURES; 'auto': 's2d-small' off the CPU; "
                           "'default': none)"),
    "turn_impl": Switch("--turn-impl", "turn_impl", "columns", ("gather", "matmul", "columns"),
                        "model.turn_impl: how the push-frame head's crops are turned ('gather': trilinear; "
                        "'matmul': tent-weight matrices; 'columns': 4 gathers of whole z columns)"),
    "scene_blocks": Switch("--scene-blocks", "scene_blocks", True, None,
                           "model.scene_blocks: 1 runs ours' 3D towers and their inputs on 2^3 blocks (no "
                           "full-resolution transposes), 0 in grid order"),
    "crop_impl": Switch("--crop-impl", "crop_impl", "gather", ("gather", "columns"),
                        "model.crop_impl: how the objects' crops of the scene memory (and the rollout "
                        "background's) sample it ('gather': trilinear per crop voxel; 'columns': whole z-columns)"),
    "shift_impl": Switch("--shift-impl", "rollout_shift_impl", "gather", ("gather", "window"),
                         "model.rollout_shift_impl: how eq. 4's neighbour term samples a translated crop"),
}
CONV = ("pad_channels", "conv_impl", "fold_s2", "conv_stride2", "turn_impl", "scene_blocks", "crop_impl")   # every
# benchmark of a model: 3D convs, crop turn, the scene's voxel layout, the objects' crops
ALL = CONV + ("shift_impl",)                       # + the rollout's (benchmarks that roll out)
FLAGS = {k: s.flag for k, s in SWITCHES.items()}


def add_flags(parser: argparse.ArgumentParser, names=ALL, help_suffix: dict | None = None) -> None:
    """Add the flags of switches `names` (SWITCHES keys) to `parser`, each defaulting to ModelConfig's
    default; `help_suffix`: {name: text} appended to a flag's help (e.g. where it applies)."""
    for k in names:
        s = SWITCHES[k]
        extra = (help_suffix or {}).get(k)
        flag_help = s.help + (f" ({extra})" if extra else "")
        if isinstance(s.default, bool):   # a bool field: 0 or 1 on the command line and in a result
            parser.add_argument(s.flag, type=int, default=int(s.default), choices=(0, 1), help=flag_help)
            continue
        parser.add_argument(s.flag, type=int if s.choices is None else str, default=s.default, choices=s.choices,
                            help=flag_help)


def model_fields(args: argparse.Namespace, names=ALL) -> dict:
    """{ModelConfig field: value} of switches `names` as parsed into `args`: `ModelConfig(**...)` or
    `config.model.update(...)` keywords."""
    return {SWITCHES[k].field: bool(getattr(args, k)) if isinstance(SWITCHES[k].default, bool) else getattr(args, k)
            for k in names}


def record(args: argparse.Namespace, names=ALL) -> dict:
    """{result key: value} of switches `names` as parsed into `args`: what a result JSON records (the
    keys check_speed.py maps back to flags through FLAGS)."""
    return {k: getattr(args, k) for k in names}
