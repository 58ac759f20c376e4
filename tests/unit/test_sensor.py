"""Fast sensor model of the roof camera (`twin.sensor`): exposure, banked Gaussian noise, rounding, clipping."""

from __future__ import annotations

import numpy as np
import pytest

from twin.sensor import BANK_SEED, SensorError, SensorNoise, quantise, shared_sensor

SHAPE = (72, 128)


def sensor(seed: int = 1, std: float = 2.0, **kw) -> SensorNoise:
    return SensorNoise(SHAPE, std, np.random.default_rng(seed), **kw)


def direct(img: np.ndarray, exposure: float) -> np.ndarray:
    """The old tail of the camera's render (`twin.camera.render_frame`) without noise."""
    return np.clip(np.rint(img * np.float32(exposure)), 0, 255).astype(np.uint8)


def test_output_dtype_and_shape_for_float_and_uint8_inputs():
    s = sensor()
    for img in (np.full(SHAPE, 100.0, np.float32), np.full(SHAPE, 100, np.uint8)):
        out = s.apply(img, 1.0)
        assert out.dtype == np.uint8 and out.shape == SHAPE
    out = np.empty(SHAPE, np.uint8)
    assert s.apply(np.full(SHAPE, 100.0, np.float32), out=out) is out


def test_noise_mean_and_std_match_the_gaussian_model():
    s = SensorNoise((360, 640), 10.0, np.random.default_rng(3))
    base = np.full(s.shape, 128.0, np.float32)
    for _ in range(3):
        r = s.apply(base, 1.0).astype(float) - 128.0
        # rounding adds a uniform ±1/2 error: variance σ² + 1/12
        assert abs(r.mean()) < 0.1
        assert abs(r.std() - np.sqrt(100 + 1 / 12)) < 0.1
    n = s.noise()
    assert n.dtype == np.float32 and n.shape == s.shape
    assert abs(n.mean()) < 0.05 and abs(n.std() - 10.0) < 0.1
    # std 2 (the camera's default): σ² + 1/12 too
    r = s.apply(base, 1.0, noise_std=2.0).astype(float) - 128.0
    assert abs(r.std() - np.sqrt(4 + 1 / 12)) < 0.03


def test_the_bank_is_standard_normal_and_read_only():
    s = sensor(bank_frames=3)
    assert s.bank.dtype == np.float32 and s.bank.size == 3 * SHAPE[0] * SHAPE[1]
    assert abs(s.bank.mean()) < 0.02 and abs(s.bank.std() - 1.0) < 0.02
    assert s.windows == 2 * SHAPE[0] * SHAPE[1] + 1
    with pytest.raises(ValueError):
        s.bank[0] = 1.0


def test_same_seed_same_frames_other_seed_other_frames():
    rng = np.random.default_rng(0)
    frames = [rng.uniform(0, 255, SHAPE).astype(np.float32) for _ in range(5)]
    a, b, c = sensor(7), sensor(7), sensor(8)
    out_a = [a.apply(f, 1.1) for f in frames]
    out_b = [b.apply(f, 1.1) for f in frames]
    out_c = [c.apply(f, 1.1) for f in frames]
    assert all(np.array_equal(x, y) for x, y in zip(out_a, out_b, strict=True))
    assert not any(np.array_equal(x, z) for x, z in zip(out_a, out_c, strict=True))


def test_shared_sensor_frames_depend_only_on_the_callers_generator():
    s = shared_sensor(SHAPE)
    assert shared_sensor(SHAPE) is s
    base = np.full(SHAPE, 90.0, np.float32)
    g1, g2 = np.random.default_rng(5), np.random.default_rng(5)
    seq1 = [s.apply(base, 1.0, noise_std=2.0, rng=g1) for _ in range(4)]
    shared_sensor((16, 16)).apply(np.zeros((16, 16), np.float32), 1.0, noise_std=2.0, rng=np.random.default_rng(9))
    seq2 = [s.apply(base, 1.0, noise_std=2.0, rng=g2) for _ in range(4)]
    assert all(np.array_equal(x, y) for x, y in zip(seq1, seq2, strict=True))
    # one draw per frame from the caller's generator, the bank from BANK_SEED
    ref = np.random.default_rng(BANK_SEED).standard_normal(4 * SHAPE[0] * SHAPE[1], dtype=np.float32)
    assert np.array_equal(s.bank, ref)
    g3, g4 = np.random.default_rng(5), np.random.default_rng(5)
    s.apply(base, 1.0, noise_std=2.0, rng=g3)
    g4.integers(0, 2 * s.windows)
    assert g3.random() == g4.random()


def test_consecutive_frames_are_not_correlated():
    s = SensorNoise((180, 320), 5.0, np.random.default_rng(11))
    base = np.full(s.shape, 128.0, np.float32)
    res = [s.apply(base, 1.0).astype(float).ravel() - 128.0 for _ in range(20)]
    corr = [abs(np.corrcoef(res[k], res[k + 1])[0, 1]) for k in range(len(res) - 1)]
    assert max(corr) < 0.02, corr  # ~1/sqrt(57600) = 0.004 for independent pixels
    assert len({r.tobytes() for r in res}) == len(res)


def test_sign_and_offset_pick_the_window():
    s = sensor()
    for _ in range(50):
        o, sign = s.draw()
        assert 0 <= o < s.windows and sign in (-1, 1)
    g1, g2 = np.random.default_rng(4), np.random.default_rng(4)
    base = np.full(SHAPE, 128.0, np.float32)
    got = s.apply(base, 1.0, noise_std=3.0, rng=g1)
    o, sign = s.draw(g2)
    want = np.clip(np.rint(base + np.float32(3.0 * sign) * s.window(o)), 0, 255).astype(np.uint8)
    assert np.abs(got.astype(int) - want.astype(int)).max() <= 1
    assert np.mean(got != want) < 1e-3


def test_exposure_and_clipping():
    s = sensor(std=2.0)
    out = s.apply(np.full(SHAPE, 200.0, np.float32), 1.5)  # 300 ± noise: saturated
    assert np.all(out == 255)
    out = s.apply(np.zeros(SHAPE, np.float32), 1.0)  # 0 ± noise: the negative half clips at 0
    assert out.min() == 0 and 0.45 < np.mean(out == 0) < 0.75
    out = s.apply(np.full(SHAPE, 100.0, np.float32), 0.5).astype(float)  # 50 ± 2
    assert abs(out.mean() - 50.0) < 0.1
    out = s.apply(np.full(SHAPE, 100, np.uint8), 1.2).astype(float)  # uint8 input: 120 ± 2
    assert abs(out.mean() - 120.0) < 0.1 and 1.5 < out.std() < 2.5


@pytest.mark.parametrize("exposure", [1.0, 0.7, 1.3, 2.0])
def test_no_noise_is_exact_rint_and_clip(exposure):
    rng = np.random.default_rng(2)
    img = rng.uniform(-20, 300, SHAPE).astype(np.float32)
    img[:4] = (np.arange(4 * SHAPE[1]).reshape(4, -1) % 256 + 0.5).astype(np.float32)  # exact ties
    want = direct(img, exposure)
    before = rng.bit_generator.state
    s = SensorNoise(SHAPE, 0.0, rng)
    after_bank = rng.bit_generator.state
    assert before != after_bank  # the bank is drawn at construction ...
    assert np.array_equal(s.apply(img, exposure), want)
    assert rng.bit_generator.state == after_bank  # ... but a noiseless frame draws nothing
    assert np.array_equal(sensor(std=2.0).apply(img, exposure, noise_std=0.0), want)
    assert np.array_equal(quantise(img, exposure), want)
    u8 = np.clip(img, 0, 255).astype(np.uint8)
    assert np.array_equal(quantise(u8, exposure), direct(u8.astype(np.float32), exposure))


def test_bad_parameters_are_rejected():
    with pytest.raises(SensorError):
        SensorNoise(SHAPE, 2.0, np.random.default_rng(0), bank_frames=1)
    with pytest.raises(SensorError):
        SensorNoise(SHAPE, -1.0, np.random.default_rng(0))
    with pytest.raises(SensorError):
        SensorNoise(SHAPE, 2.0, 0)  # not a Generator
    s = sensor()
    with pytest.raises(SensorError):
        s.apply(np.zeros((10, 10), np.float32))
    with pytest.raises(SensorError):
        s.apply(np.zeros(SHAPE, np.float64))
    with pytest.raises(SensorError):
        s.apply(np.zeros(SHAPE, np.float32), 0.0)
    with pytest.raises(SensorError):
        s.apply(np.zeros(SHAPE, np.float32), noise_std=float("nan"))
    with pytest.raises(SensorError):
        s.window(s.windows)
