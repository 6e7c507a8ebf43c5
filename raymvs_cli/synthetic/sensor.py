"""The camera sensor of the synthetic renders: exposure, white balance, vignetting, noise, blur and
JPEG-like quantisation, drawn per scene so that photos look like photos (and differ).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np


@dataclass(frozen=True)
class Sensor:
    """Per-scene camera sensor model (per-view jitter is applied on top).

    Attributes:
        exposure: linear gain applied to the radiance.
        exposure_jitter: relative per-view exposure jitter (uniform +-).
        wb_jitter: std of the per-view, per-channel white-balance gain.
        vignetting: relative darkening at the image corners (0 = none).
        blur_sigma: Gaussian blur sigma in pixels (0 = none).
        shot_noise: variance per unit of linear signal (Poisson-like noise).
        read_noise: std of the signal-independent noise (linear units).
        gamma: display gamma (encoded = linear ** (1 / gamma)).
        jpeg_quality: 0 = none, else the image goes through JPEG at this quality (artefacts of
            real photo sets); the result is still returned as an array (stored as PNG).
    """

    exposure: float = 1.0
    exposure_jitter: float = 0.08
    wb_jitter: float = 0.02
    vignetting: float = 0.15
    blur_sigma: float = 0.3
    shot_noise: float = 0.001
    read_noise: float = 0.003
    gamma: float = 2.2
    jpeg_quality: int = 0


def random_sensor(rng: np.random.Generator) -> Sensor:
    """A random but plausible sensor."""
    return Sensor(
        exposure=float(rng.uniform(0.8, 1.25)),
        exposure_jitter=float(rng.uniform(0.0, 0.12)),
        wb_jitter=float(rng.uniform(0.0, 0.03)),
        vignetting=float(rng.uniform(0.0, 0.35)),
        blur_sigma=float(rng.uniform(0.0, 0.7)),
        shot_noise=float(np.exp(rng.uniform(np.log(1e-4), np.log(4e-3)))),
        read_noise=float(np.exp(rng.uniform(np.log(5e-4), np.log(1e-2)))),
        gamma=float(rng.uniform(1.9, 2.4)),
        jpeg_quality=int(rng.integers(80, 99)) if rng.random() < 0.4 else 0,
    )


def apply_sensor(
    linear: np.ndarray, K: np.ndarray, rng: np.random.Generator, sensor: Sensor
) -> np.ndarray:
    """(H, W, 3) float32 linear radiance -> (H, W, 3) uint8 image (see module docstring)."""
    H, W = linear.shape[:2]
    gain = sensor.exposure * (1 + rng.uniform(-1, 1) * sensor.exposure_jitter)
    wb = 1 + rng.normal(0, sensor.wb_jitter, 3)
    wb /= wb[1]
    img = linear * (np.float32(gain) * wb.astype(np.float32))[None, None]
    if sensor.vignetting > 0:
        yy, xx = np.mgrid[0:H, 0:W].astype(np.float32)
        r2 = ((xx - K[0, 2]) / (W / 2)) ** 2 + ((yy - K[1, 2]) / (H / 2)) ** 2
        img *= (1 - sensor.vignetting * r2 / 2)[..., None].astype(np.float32)
    if sensor.blur_sigma > 0.05:
        img = cv2.GaussianBlur(img, (0, 0), sensor.blur_sigma)
    img = np.clip(img, 0, None)
    sigma = np.sqrt(sensor.shot_noise * img + sensor.read_noise**2).astype(np.float32)
    img = img + sigma * rng.standard_normal(img.shape, dtype=np.float32)
    img = np.clip(img, 0, 1) ** np.float32(1 / sensor.gamma)
    out = np.round(img * 255).astype(np.uint8)
    if sensor.jpeg_quality > 0:
        ok, buf = cv2.imencode(
            ".jpg", out[:, :, ::-1], [cv2.IMWRITE_JPEG_QUALITY, sensor.jpeg_quality]
        )
        if ok:
            out = np.ascontiguousarray(cv2.imdecode(buf, cv2.IMREAD_COLOR)[:, :, ::-1])
    return out
