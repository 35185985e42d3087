"""Shared fixtures. The suite runs against an installed wheel
(tests/tests/python_package.rs builds it with maturin and installs it into a
temporary directory on PYTHONPATH); FASTSLOW_TINY_CKPT names a tiny random
checkpoint written by the engine's synth, FASTSLOW_BIN the `fastslow` CLI."""

import os

import numpy as np
import pytest

import fastslow


@pytest.fixture(scope="session")
def tiny_model():
    return fastslow.Model.synthetic("tiny", seed=0)


@pytest.fixture(scope="session")
def tiny_ckpt():
    path = os.environ.get("FASTSLOW_TINY_CKPT")
    if not path:
        pytest.skip("FASTSLOW_TINY_CKPT is not set (the Rust driver sets it)")
    return path


def frame(t, shape=(4, 128), dtype=np.float32):
    """The synthetic frame of tick t: deterministic values in [-0.5, 0.5)."""
    n = shape[0] * shape[1]
    i = np.arange(n, dtype=np.int64)
    return (((i * 7 + t * 13) % 101) / 101.0 - 0.5).astype(dtype).reshape(shape)
