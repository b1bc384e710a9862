"""benchmarks/impl_flags: the implementation switches' flags are ModelConfig's fields with its defaults and
values, and every benchmark that takes them parses the same names into the same ModelConfig fields."""
import dataclasses

import pytest

from benchmarks import bench_mpc, bench_train, impl_flags
from benchmarks import profile_step as ps
from gphys_jax import nets
from gphys_jax.kinds.core import CROP_IMPLS, ROLLOUT_SHIFT_IMPLS
from gphys_jax.kinds.frames import TURN_IMPLS
from gphys_jax.model import ModelConfig


def test_switches_are_model_config_fields_with_its_defaults_and_values():
    defaults = {f.name: f.default for f in dataclasses.fields(ModelConfig)}
    values = {"conv_impl_gpu": nets.GPU_CONV_IMPLS, "conv_fold_s2": nets.FOLD_S2_MODES, "conv_stride2": nets.STRIDE2_IMPLS,
              "rollout_shift_impl": ROLLOUT_SHIFT_IMPLS, "conv_pad_channels": None, "turn_impl": TURN_IMPLS,
              "scene_blocks": None, "crop_impl": CROP_IMPLS}
    for s in impl_flags.SWITCHES.values():
        assert s.default == defaults[s.field], s
        assert s.choices == values[s.field], s
    assert set(impl_flags.ALL) == set(impl_flags.SWITCHES)


SET = ["--pad-channels", "8", "--conv-impl", "xla", "--fold-s2", "pair", "--conv-stride2", "s2d", "--turn-impl", "matmul",
       "--scene-blocks", "0", "--crop-impl", "columns"]
WANT = dict(conv_pad_channels=8, conv_impl_gpu="xla", conv_fold_s2="pair", conv_stride2="s2d", turn_impl="matmul",
            scene_blocks=0, crop_impl="columns")


@pytest.mark.parametrize("parse, names, extra", [
    (bench_train.parse_args, impl_flags.CONV, []),
    (lambda a: bench_mpc.parser().parse_args(a), impl_flags.ALL, ["--shift-impl", "window"]),
    (ps.parse_args, impl_flags.ALL, ["--plan", "64x1", "--shift-impl", "window"]),
])
def test_every_benchmark_parses_the_same_flags_into_the_same_fields(parse, names, extra):
    want = dict(WANT, **({"rollout_shift_impl": "window"} if "shift_impl" in names else {}))
    args = parse(SET + extra)
    assert impl_flags.model_fields(args, names) == want
    assert impl_flags.record(args, names) == {k: want[impl_flags.SWITCHES[k].field] for k in names}
    ModelConfig(**impl_flags.model_fields(args, names))           # values ModelConfig accepts
    assert impl_flags.model_fields(parse([]), names) == {impl_flags.SWITCHES[k].field: impl_flags.SWITCHES[k].default
                                                         for k in names}
