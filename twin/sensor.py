"""Fast sensor model for the synthetic roof camera: exposure, Gaussian read noise, rounding and clipping to uint8.

Why
---
The straightforward tail of a render, ``clip(rint(img * exposure + std * N(0, 1)), 0, 255).astype(uint8)``,
costs ~10 ms per 1280 × 720 frame, almost all of it drawing 921 600 fresh normals. Here the normals are
drawn once, into a *bank* of a few frames' worth, and every frame takes a window of the bank: the whole
per-frame tail is one ``cv2.addWeighted`` pass (saturating, rounding float → uint8), ~0.2–0.6 ms.

Statistics (what is true of the noise, and what is not)
-------------------------------------------------------
The bank is ``bank_frames · H · W`` independent standard normals (float32), drawn once. Frame k's noise is
``s_k · bank[o_k : o_k + H·W]`` reshaped to (H, W), with the offset o_k uniform over the
``(bank_frames − 1) · H·W + 1`` possible windows and the sign s_k = ±1, both drawn from the frame's
generator (one ``integers`` draw per frame, nothing else).

- Within one frame the noise is exactly what the direct model gives: H·W independent N(0, noise_std²)
  values (one bank sample per pixel, no pixel repeats inside a frame).
- Between two frames the same pixel gets two different bank samples unless the two offsets are equal
  (probability 1 / windows, ~4e-7 for the default bank of 4 frames at 1280 × 720), so the per-pixel
  correlation between frames is zero and a temporal average at a pixel still falls like 1/√n.
- But frames are **not independent**: frame j is, where the windows overlap, frame k *shifted* by
  d = o_j − o_k samples in raster order (d // W rows and d mod W columns, wrapping at the row ends) and
  multiplied by s_j · s_k. A detector that cross-correlates frames over shifts would find it; nothing
  in this project does (the localiser works on one frame at a time).
- The pool is finite: over a long run a pixel's values are draws, with replacement, from the
  ~(bank_frames − 1) · H·W bank samples its windows cover, so its temporal mean and variance converge to that
  pool's empirical ones (off from 0 and noise_std² by ~1/√(pool size), ~5e-4 · noise_std), not to the exact
  population values.
- Rounding is round-half-to-even with saturation to [0, 255] (OpenCV's saturate_cast, like ``np.rint`` then
  ``np.clip``). With noise, ``addWeighted`` evaluates ``img · exposure + std · n`` in one float expression, so
  at exact ties a few pixels per million may differ by 1 grey level from the two-step numpy formula. Without
  noise (noise_std = 0) the result equals ``clip(rint(img * float32(exposure)), 0, 255)`` exactly (checked
  with OpenCV 5.1 on ties and out-of-range values, `tests/unit/test_sensor.py`).

`shared_sensor` keeps one bank per frame shape for every generator: frames from generators with different
seeds are windows of the same pool (shifted copies of each other in the same sense).

Determinism: the output is a function of the bank (the generator it was drawn from, or ``BANK_SEED`` for
`shared_sensor`), the input frames and the per-frame generator's state, so a given seed and frame sequence
gives the same frames. It does *not* reproduce the old direct model's frames (it uses the generator
differently).
"""

from __future__ import annotations

import functools
import math

import cv2
import numpy as np

__all__ = ["BANK_SEED", "SensorError", "SensorNoise", "quantise", "shared_sensor"]

BANK_SEED = 0x5E05  # seed of the shared bank (`shared_sensor`); per-frame draws come from the caller's generator


class SensorError(ValueError):
    """A sensor model or a frame with impossible parameters."""


def _check_exposure(exposure: float) -> float:
    e = float(exposure)
    if not (math.isfinite(e) and e > 0):
        raise SensorError(f"exposure must be a positive finite gain, got {exposure!r}")
    return e


def _check_image(img, shape: tuple[int, int] | None = None) -> np.ndarray:
    if not isinstance(img, np.ndarray) or img.dtype not in (np.float32, np.uint8) or img.ndim != 2:
        raise SensorError("the sensor needs a 2-D float32 or uint8 image of grey levels")
    if shape is not None and img.shape != shape:
        raise SensorError(f"image shape {img.shape} does not match the sensor's {shape}")
    return img


def quantise(img: np.ndarray, exposure: float = 1.0, out: np.ndarray | None = None) -> np.ndarray:
    """uint8 ``clip(rint(img * exposure), 0, 255)`` without noise (img float32 or uint8, 2-D); one cv2 pass.

    Equals the numpy formula with ``np.float32(exposure)`` exactly (round half to even, saturation).
    """
    img = _check_image(img)
    e = _check_exposure(exposure)
    return cv2.addWeighted(img, e, img, 0.0, 0.0, dst=out, dtype=cv2.CV_8U)


class SensorNoise:
    """Exposure + Gaussian read noise + rounding + clipping for (H, W) grey frames, from a precomputed bank.

    Parameters
    ----------
    shape : (H, W) of the frames (px).
    noise_std : default noise standard deviation (grey levels, ≥ 0); `apply` may override it per frame
        (the bank holds unit normals, so changing it costs nothing).
    rng : the generator the bank is drawn from (once, ``bank_frames · H · W`` normals), and the default
        generator of the per-frame draws.
    bank_frames : frames' worth of normals in the bank (≥ 2; default 4 = 14 MiB at 1280 × 720, ~35 ms to draw).

    See the module docstring for the exact statistics (i.i.d. within a frame, shifted copies across frames).
    """

    def __init__(self, shape: tuple[int, int], noise_std: float, rng: np.random.Generator, *,
                 bank_frames: int = 4):
        h, w = (int(v) for v in shape)
        if (h, w) != tuple(shape) or h < 1 or w < 1:
            raise SensorError(f"shape must be (H, W) in whole pixels, got {shape!r}")
        if int(bank_frames) != bank_frames or bank_frames < 2:
            raise SensorError(f"bank_frames must be an integer ≥ 2 (1 would repeat the pattern), got {bank_frames!r}")
        if not isinstance(rng, np.random.Generator):
            raise SensorError("rng must be a numpy.random.Generator")
        self.shape = (h, w)
        self.noise_std = self._check_std(noise_std)
        self.rng = rng
        self.bank_frames = int(bank_frames)
        self._n = h * w
        self.bank = rng.standard_normal(self.bank_frames * self._n, dtype=np.float32)
        self.bank.flags.writeable = False
        self.windows = len(self.bank) - self._n + 1  # possible offsets

    @staticmethod
    def _check_std(noise_std: float) -> float:
        s = float(noise_std)
        if not (math.isfinite(s) and s >= 0):
            raise SensorError(f"noise_std must be a finite number ≥ 0, got {noise_std!r}")
        return s

    def draw(self, rng: np.random.Generator | None = None) -> tuple[int, int]:
        """(offset, sign) of the next frame's window, one draw from `rng` (default: the sensor's generator)."""
        k = int((rng if rng is not None else self.rng).integers(0, 2 * self.windows))
        return k >> 1, 1 - 2 * (k & 1)

    def window(self, offset: int) -> np.ndarray:
        """The bank's unit-normal window at `offset`, as a read-only float32 (H, W) view (no copy)."""
        if not 0 <= offset < self.windows:
            raise SensorError(f"offset must be in [0, {self.windows}), got {offset!r}")
        return self.bank[offset:offset + self._n].reshape(self.shape)

    def noise(self, rng: np.random.Generator | None = None, noise_std: float | None = None) -> np.ndarray:
        """The next frame's noise (float32 (H, W), grey levels) as a new array; draws like `apply` does."""
        offset, sign = self.draw(rng)
        s = self.noise_std if noise_std is None else self._check_std(noise_std)
        return self.window(offset) * np.float32(sign * s)

    def apply(self, img: np.ndarray, exposure: float = 1.0, *, noise_std: float | None = None,
              rng: np.random.Generator | None = None, out: np.ndarray | None = None) -> np.ndarray:
        """uint8 ``clip(rint(img · exposure + noise_std · n), 0, 255)`` of a float32 or uint8 (H, W) frame.

        n is the next window of the bank (one ``integers`` draw from `rng`, default the sensor's generator).
        noise_std = 0 (given or the default) draws nothing and gives `quantise` exactly. `out`: an optional
        uint8 (H, W) array to write into (do not reuse it while an earlier frame is still in use).
        """
        img = _check_image(img, self.shape)
        e = _check_exposure(exposure)
        s = self.noise_std if noise_std is None else self._check_std(noise_std)
        if out is not None and (out.dtype != np.uint8 or out.shape != self.shape):
            raise SensorError("out must be a uint8 array of the sensor's shape")
        if s == 0:
            return cv2.addWeighted(img, e, img, 0.0, 0.0, dst=out, dtype=cv2.CV_8U)
        offset, sign = self.draw(rng)
        return cv2.addWeighted(img, e, self.window(offset), sign * s, 0.0, dst=out, dtype=cv2.CV_8U)


@functools.lru_cache(maxsize=4)
def shared_sensor(shape: tuple[int, int], bank_frames: int = 4) -> SensorNoise:
    """One SensorNoise per frame shape whose bank is drawn from ``default_rng(BANK_SEED)`` (built on first use).

    For callers that get a generator per frame (``twin.camera.render_frame``): pass it to ``apply(..., rng=rng)``;
    only the window is drawn from it, so the frames depend on that generator's seed and nothing else, and no
    per-generator bank is kept. Every generator shares this one pool of normals (see the module docstring).
    Read-only after construction, so it is safe to share between threads.
    """
    return SensorNoise(tuple(shape), 0.0, np.random.default_rng(BANK_SEED), bank_frames=bank_frames)
