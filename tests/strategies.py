"""Hypothesis strategies the property tests share (`from tests.strategies import ...`).

    derandomized(n)        # settings: n examples, no deadline, the same examples every run
    floats(lo, hi)         # finite, no subnormals
    vec3(lo, hi)           # (x, y, z) of floats(lo, hi)
    unit_quats()           # f32[4] unit quaternion (w, x, y, z)
"""
import numpy as np
from hypothesis import settings, strategies as st


def derandomized(max_examples: int) -> settings:
    """Settings of a property test: `max_examples` examples, no deadline (the first example compiles), and
    derandomized, so the suite draws the same examples on every run."""
    return settings(max_examples=max_examples, deadline=None, derandomize=True)


def floats(lo: float, hi: float):
    """Finite floats in [lo, hi] without subnormals: XLA on the CPU flushes them to zero (1e-42 > 0 in numpy
    but not inside a jitted function), so a subnormal input tests the flush, not the code."""
    return st.floats(lo, hi, allow_nan=False, allow_infinity=False, allow_subnormal=False)


def vec3(lo: float, hi: float):
    """(x, y, z) tuples of `floats(lo, hi)`."""
    return st.tuples(floats(lo, hi), floats(lo, hi), floats(lo, hi))


@st.composite
def unit_quats(draw):
    """f32[4]: a unit quaternion (w, x, y, z); near-zero draws are moved towards the identity before
    normalising, so every rotation is well defined."""
    q = np.array(draw(st.tuples(*[floats(-1, 1)] * 4)), np.float64)
    if np.linalg.norm(q) < 0.1:
        q = np.array([1.0, 0.0, 0.0, 0.0]) + q
    return (q / np.linalg.norm(q)).astype(np.float32)
