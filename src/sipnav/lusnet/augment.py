"""Training augmentation: the paper's random flip and rotation, plus ultrasound-specific
transforms aimed at real images (gain, TGC, depth attenuation, shadows, haze, speckle
reduction, blur, noise, zoom). Geometric and intensity transforms come from
albumentations and usaugment (Ostvik et al.'s ultrasound transforms)."""

from __future__ import annotations

import random
from dataclasses import dataclass

import numpy as np

__all__ = ["FourierStyle", "USAugment"]


@dataclass(frozen=True)
class USAugmentConfig:
    """Strengths of the augmentation.

    Attributes
    ----------
    rotate_deg: maximum rotation (the paper's random rotation).
    zoom: scale range (real scanners show other depths and sectors).
    p_us: probability of each ultrasound-specific transform.
    """

    rotate_deg: float = 10.0
    zoom: tuple[float, float] = (0.85, 1.35)
    p_us: float = 0.35


class USAugment:
    """Callable ``(image uint8 (H, W), masks uint8 (2, H, W), rng) -> (image, masks)``.

    Deterministic for a given ``rng`` (albumentations and usaugment are seeded from it).
    """

    def __init__(self, config: USAugmentConfig | None = None) -> None:
        import albumentations as A
        from usaugment.albumentations import DepthAttenuation, GaussianShadow, HazeArtifact, SpeckleReduction

        c = self.config = config or USAugmentConfig()
        self.geometric = A.Compose(
            [
                A.HorizontalFlip(p=0.5),
                A.Affine(rotate=(-c.rotate_deg, c.rotate_deg), scale=c.zoom, translate_percent=(-0.06, 0.06), p=0.8),
            ]
        )
        self.ultrasound = A.Compose(
            [
                DepthAttenuation(attenuation_rate=(0.0, 2.0), p=c.p_us),
                GaussianShadow(strength=(0.2, 0.6), p=c.p_us),
                HazeArtifact(p=c.p_us),
                SpeckleReduction(p=c.p_us),
            ]
        )
        self.intensity = A.Compose(
            [
                A.RandomBrightnessContrast(brightness_limit=0.25, contrast_limit=0.3, p=0.8),
                A.RandomGamma(gamma_limit=(70, 150), p=0.5),
                A.GaussianBlur(blur_limit=(3, 5), p=0.3),
                A.GaussNoise(std_range=(0.01, 0.06), p=0.3),
            ]
        )

    def _tgc(self, img: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """A random smooth time-gain-compensation curve along depth (rows)."""
        knots = rng.uniform(0.7, 1.3, 5)
        curve = np.interp(np.linspace(0, 4, img.shape[0]), np.arange(5), knots)
        return img * curve[:, None].astype(np.float32)

    def __call__(self, image: np.ndarray, masks: np.ndarray, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        seed = int(rng.integers(2**31 - 1))
        # usaugment draws from the global `random` and `numpy.random` states: seed both per call.
        random.seed(seed)
        np.random.seed(seed)
        for comp, k in ((self.geometric, 0), (self.ultrasound, 1), (self.intensity, 2)):
            comp.set_random_seed(seed + k)
        out = self.geometric(image=image, masks=list(masks))
        img, msk = out["image"], np.stack(out["masks"])
        fan = (img > 3).astype(np.uint8)
        x = img.astype(np.float32) / 255.0
        x = self.ultrasound(image=x, scan_mask=fan)["image"]
        if rng.random() < 0.5:
            x = self._tgc(x, rng)
        x = np.clip(x, 0.0, 1.0).astype(np.float32)
        x = self.intensity(image=x)["image"]
        x = np.where(fan > 0, x, 0.0)
        return (np.clip(x, 0, 1) * 255 + 0.5).astype(np.uint8), msk


class FourierStyle:
    """Fourier-domain adaptation (Yang & Soatto, FDA, CVPR 2020) from unlabelled real frames.

    With probability ``p`` the low-frequency amplitude spectrum of a training image (a square of
    half-width ``beta`` times the image size, ``beta`` drawn in ``beta_range``) is replaced by that of a
    random real frame, its phase kept: the real scanner's brightness, gain curve and texture statistics,
    the simulated anatomy. Inside the image's own fan only; labels are unchanged.

    ``real``: ``(N, H, W)`` uint8 real frames on the network's grid (see :func:`sipnav.eval.realism.real_frames`).
    """

    def __init__(self, real: np.ndarray, p: float = 0.5, beta_range: tuple[float, float] = (0.005, 0.05)) -> None:
        real = np.asarray(real)
        if real.ndim != 3 or not len(real):
            raise ValueError(f"FourierStyle: real frames must be (N, H, W), got shape {real.shape}")
        self.amp = np.abs(np.fft.fft2(real.astype(np.float32)))
        self.p, self.beta_range = float(p), beta_range

    def __call__(self, image: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        if rng.random() >= self.p or image.shape != self.amp.shape[1:]:
            return image
        h, w = image.shape
        f = np.fft.fft2(image.astype(np.float32))
        amp, pha = np.abs(f), np.angle(f)
        b = max(1, int(rng.uniform(*self.beta_range) * min(h, w)))
        src = self.amp[int(rng.integers(len(self.amp)))]
        for ys in (slice(0, b), slice(h - b, h)):  # the four corners of the unshifted spectrum: low frequencies
            for xs in (slice(0, b), slice(w - b, w)):
                amp[ys, xs] = src[ys, xs]
        out = np.real(np.fft.ifft2(amp * np.exp(1j * pha)))
        return np.where(image > 3, np.clip(out, 0, 255), 0).astype(np.uint8)
