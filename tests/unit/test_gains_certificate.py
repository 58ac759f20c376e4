"""Certificates and their numpy check (services/gains/certificate.py), which must not need cvxpy."""

from __future__ import annotations

import math
import os
import pickle
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from services.common.gains import GAIN_PRESETS
from services.common.limits import A_SAFE
from services.gains.certificate import A_ERR, B_V, Certificate, CertificateError, check_axis, check_certificate
from services.gains.synthesizer import GainSynthesizer

STEP_KW = dict(a_plan=0.0, alpha_plan=0.0, init_error=(0.649, 0.0), y=0.95 * A_SAFE)


@pytest.fixture(scope="module")
def rate_cert() -> Certificate:
    return GainSynthesizer().solve()


@pytest.fixture(scope="module")
def step_cert() -> Certificate:
    return GainSynthesizer().solve(**STEP_KW)


# ----------------------------------------------------------------------------- the numpy check


def test_every_certificate_rechecks(rate_cert, step_cert):
    for c in (rate_cert, step_cert):
        assert check_certificate(c) is c
        for ac in c.axes.values():
            assert check_axis(ac, c.control_hz) == []
            assert np.all(np.linalg.eigvalsh(ac.W) > 0)
            for b in (ac.b_min, ac.b_max):
                assert np.linalg.eigvals(A_ERR + b * B_V @ ac.K).real.max() <= -ac.alpha * (1 - 1e-6)


def _tamper(cert: Certificate, axis: str = "theta", **kw) -> Certificate:
    axes = dict(cert.axes)
    axes[axis] = replace(axes[axis], **kw)
    return replace(cert, axes=axes)


def test_a_tampered_certificate_fails_the_check(rate_cert):
    W = rate_cert.axes["theta"].W
    off = 1.01 * math.sqrt(W[0, 0] * W[1, 1])  # |W12| > √(W11 W22): W loses PSD
    bad = _tamper(rate_cert, W=np.array([[W[0, 0], off], [off, W[1, 1]]]))
    with pytest.raises(CertificateError, match="not positive definite"):
        check_certificate(bad)
    with pytest.raises(CertificateError, match="initial error"):  # ellipsoid shrunk below the start set
        check_certificate(_tamper(rate_cert, W=0.2 * W))
    with pytest.raises(CertificateError, match="invariance"):  # a softer θ gain breaks invariance
        check_certificate(_tamper(rate_cert, kd=0.5 * rate_cert.axes["theta"].kd))
    with pytest.raises(CertificateError, match="published gains"):
        check_certificate(replace(rate_cert, gains=GAIN_PRESETS["paper-safe"]))
    with pytest.raises(CertificateError, match="stated"):
        check_certificate(replace(rate_cert, theta_rate_bound=0.4))
    with pytest.raises(CertificateError, match="does not cover the loads"):
        check_certificate(_tamper(rate_cert, b_max=1.5))
    assert isinstance(CertificateError(["x"]), RuntimeError)


# Run with cvxpy made unimportable (sys.modules["cvxpy"] = None makes `import cvxpy`, and any
# cvxpy submodule import, raise ImportError): unpickling imports services.gains.certificate and
# what it imports, then the check runs on a good and on a tampered certificate.
_NO_CVXPY = """
import pickle, sys
sys.modules["cvxpy"] = None
import services.gains.certificate as certificate
good, bad = pickle.loads(sys.stdin.buffer.read())
assert certificate.check_certificate(good) is not None
try:
    certificate.check_certificate(bad)
except certificate.CertificateError as exc:
    assert "does not cover the loads" in str(exc), exc
else:
    raise AssertionError("the tampered certificate passed the check")
assert sys.modules["cvxpy"] is None
print(sorted(m for m in sys.modules if m.startswith("services.gains")))
"""


def test_the_check_imports_and_runs_without_cvxpy(rate_cert):
    data = pickle.dumps((rate_cert, _tamper(rate_cert, b_max=1.5)))
    root = Path(__file__).resolve().parents[2]
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(filter(None, (str(root), os.environ.get("PYTHONPATH"))))}
    r = subprocess.run([sys.executable, "-c", _NO_CVXPY], input=data, capture_output=True, cwd=root, env=env,
                       timeout=120, check=False)
    assert r.returncode == 0, r.stderr.decode()
    loaded = r.stdout.decode()
    assert "services.gains.certificate" in loaded and "services.gains.sdp" not in loaded
    assert "services.gains.synthesizer" not in loaded
