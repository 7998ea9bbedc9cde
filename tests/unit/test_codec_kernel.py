"""The compiled binary encoders (gatewayd/_codec.c) against the Python encoders of gatewayd.codec.

Each case encodes the same sample with ``binary`` (the compiled path where it applies) and with
``binary_reference`` and compares the bytes; inputs the compiled code does not take (lists,
float32, wrong shapes, odd times) must reach the Python code and behave exactly as before.

Set GATEWAYD_REQUIRE_KERNELS=1 (CI) to make a missing extension a failure instead of a skip.
"""
from __future__ import annotations

import os

import numpy as np
import pytest

from gatewayd import codec

compiled = codec._wrench_v1 is not None
needs_kernel = pytest.mark.skipif(not compiled, reason="gatewayd._codec not built")


def test_the_compiled_encoders_are_built_when_required():
    if os.environ.get("GATEWAYD_REQUIRE_KERNELS", "").strip() not in ("", "0"):
        assert compiled, "GATEWAYD_REQUIRE_KERNELS=1 but gatewayd._codec is missing"
    elif not compiled:
        pytest.skip("gatewayd._codec not built")


def _times(rng):
    return [1.7e9 + rng.uniform(0, 1e6), 0.0, -1.25, 1e-9, 0.5e-9, 1.5e-9, 2.5e-9, 1797150889.4325,
            float(rng.uniform(-1e9, 5e9)), 9.1e9]


def _seqs():
    return [0, 1, 2**32 - 1, 2**32, 2**40 + 5, -1, 10**30]


@needs_kernel
@pytest.mark.parametrize("conv", [codec.ON_ROBOT, codec.BY_ROBOT])
def test_wrench_bytes_equal_the_reference(conv):
    c = codec.WrenchCodec("kf", "base", conv)
    rng = np.random.default_rng(1)
    n = 0
    for t in _times(rng):
        for seq in _seqs():
            for torque in (True, False):
                A = rng.normal(size=(6, 6))
                cov = A @ A.T if torque else (A @ A.T)[:3, :3]
                f, tq = rng.normal(size=3), rng.normal(size=3) if torque else None
                if rng.random() < 0.2:
                    f[1] = np.nan
                kw = dict(seq=seq, t=t, force=f, torque=tq, cov=cov, p_contact=float(rng.random()),
                          contact=bool(rng.random() < 0.5), valid=bool(rng.random() < 0.7))
                flags = ((codec.F_VALID if kw["valid"] else 0) | (codec.F_CONTACT if kw["contact"] else 0)
                         | c._conv_flag | (codec.F_HAS_TORQUE if torque else 0))
                assert codec._wrench_v1(flags, seq, t, f, tq, cov, kw["p_contact"]) is not None
                assert c.binary(**kw) == c.binary_reference(**kw)
                # views with strides (the estimators' slices) take the compiled path too
                big = np.zeros((12, 12))
                big[::2, ::2][:cov.shape[0], :cov.shape[1]] = cov
                kw2 = {**kw, "cov": big[::2, ::2][:cov.shape[0], :cov.shape[1]]}
                assert c.binary(**kw2) == c.binary_reference(**kw)
                n += 1
    assert n == 2 * len(_seqs()) * 10


@needs_kernel
def test_wrench_inputs_the_compiled_code_declines_reach_the_reference():
    c = codec.WrenchCodec("kf")
    cov6 = np.eye(6)
    assert codec._wrench_v1(1, 0, 1.0, [1.0, 2.0, 3.0], None, np.eye(3), 0.5) is None      # a list
    assert codec._wrench_v1(1, 0, 1.0, np.ones(3, np.float32), None, np.eye(3), 0.5) is None
    assert codec._wrench_v1(1, 0, float("nan"), np.ones(3), None, np.eye(3), 0.5) is None
    assert codec._wrench_v1(1, 0, 9.21e9, np.ones(3), None, np.eye(3), 0.5) is None
    for kw in (dict(force=[1, 2, 3], torque=[0, 0, 1], cov=cov6.tolist()),
               dict(force=np.ones(3, np.float32), torque=None, cov=np.eye(3)),
               dict(force=np.ones(3), torque=np.ones(3), cov=np.eye(6), p_contact=np.float64(0.25))):
        assert c.binary(seq=3, t=9.21e9, **kw) == c.binary_reference(seq=3, t=9.21e9, **kw)
        assert c.binary(seq=3, t=2.5, **kw) == c.binary_reference(seq=3, t=2.5, **kw)
    for bad in (dict(force=np.ones(4), cov=np.eye(3)), dict(force=np.ones(3), torque=np.ones(3), cov=np.eye(3)),
                dict(force=np.ones(3), cov=np.eye(6))):
        with pytest.raises(ValueError):
            c.binary(seq=0, t=1.0, **bad)
    with pytest.raises(ValueError, match="finite time"):
        c.binary(seq=0, t=float("inf"), force=np.ones(3), cov=np.eye(3))


@needs_kernel
def test_contact_bytes_equal_the_reference():
    c = codec.ContactCodec("kf")
    rng = np.random.default_rng(2)
    for t in _times(rng):
        for seq in _seqs():
            for d in (None, rng.normal(size=3), np.array([np.nan, 0.0, 1.0])):
                kw = dict(seq=seq, t=t, p_contact=float(rng.random()), contact=bool(rng.random() < 0.5),
                          threshold=0.95, direction=d, valid=bool(rng.random() < 0.7))
                assert c.binary(**kw) == c.binary_reference(**kw)
    kw = dict(seq=1, t=1.0, p_contact=0.5, contact=True, threshold=0.9, direction=[0.0, 0.0, 1.0])
    assert codec._contact_v1(3, 1, 1.0, 0.5, 0.9, [0.0, 0.0, 1.0]) is None and \
        c.binary(**kw) == c.binary_reference(**kw)


@needs_kernel
@pytest.mark.parametrize("n", [1, 7, 28])
def test_joints_bytes_equal_the_reference(n):
    c = codec.JointsCodec(n, [f"j{i}" for i in range(n)])
    rng = np.random.default_rng(n)
    for t in _times(rng):
        for seq in _seqs():
            q, dq = rng.normal(size=n), rng.normal(size=n)
            for tau, cur in ((rng.normal(size=n), rng.normal(size=n)), (None, None), (rng.normal(size=n), None)):
                mask = int(rng.integers(0, 2**n)) if rng.random() < 0.5 else None
                kw = dict(seq=seq, t=t, q=q, dq=dq, tau=tau, current=cur, valid=bool(rng.random() < 0.8),
                          valid_mask=mask)
                assert c.binary(**kw) == c.binary_reference(**kw)
    with pytest.raises(ValueError, match="valid_mask"):
        c.binary(seq=0, t=1.0, q=np.zeros(n), dq=np.zeros(n), valid_mask=1 << n)
    with pytest.raises(ValueError, match="expected"):
        c.binary(seq=0, t=1.0, q=np.zeros(n + 1), dq=np.zeros(n))
    kw = dict(seq=0, t=1.0, q=list(range(n)), dq=np.zeros(n, np.float32))
    assert c.binary(**kw) == c.binary_reference(**kw)
