"""Figures and overlays (matplotlib / OpenCV). Only reports and the CLI call these."""

from __future__ import annotations

from pathlib import Path

import numpy as np

__all__ = ["overlay_masks", "image_statistics", "read_clip_frame", "sim_vs_real_figure", "REAL_CREDIT"]

#: Credit line for frames of the real CC BY 4.0 clips (see shared/data/lus-real-cc-by/README.md).
REAL_CREDIT = (
    "Real frames: healthy volunteers recorded by Charlotte Buhre (Neuruppin), via Born et al., "
    "POCUS dataset, CC BY 4.0; middle frame of each clip, resized to 256x256, no other change."
)

#: Real clips that show the SIP (bat sign), per the data set's README.
REAL_SIP_CLIPS = (
    "Reg_Image_182106_crop.mp4",
    "Reg_pat1Image_133043.mpeg",
    "Reg_pat3Image_134711.mpeg",
    "Reg_pat4Image_140238.mpeg",
)


def overlay_masks(image: np.ndarray, pl: np.ndarray, rs: np.ndarray, alpha: float = 0.25) -> np.ndarray:
    """BGR overlay ``(H, W, 3)`` uint8 of a grey image with PL (yellow) and RS (blue) masks."""
    import cv2

    bgr = cv2.cvtColor(image, cv2.COLOR_GRAY2BGR) if image.ndim == 2 else image.copy()
    colour = bgr.copy()
    colour[rs.astype(bool)] = (255, 80, 0)
    colour[pl.astype(bool)] = (0, 230, 255)
    out = cv2.addWeighted(bgr, 1 - alpha, colour, alpha, 0)
    for mask, c in ((pl, (0, 230, 255)), (rs, (255, 80, 0))):
        contours, _ = cv2.findContours(mask.astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
        cv2.drawContours(out, contours, -1, c, 1)
    return out


def read_clip_frame(path: Path, fraction: float = 0.5) -> np.ndarray:
    """Grey frame ``(H, W)`` uint8 at ``fraction`` of a video clip."""
    import cv2

    if not Path(path).is_file():
        raise FileNotFoundError(f"clip {str(path)!r} does not exist")
    cap = cv2.VideoCapture(str(path))
    n = int(cap.get(cv2.CAP_PROP_FRAME_COUNT))
    cap.set(cv2.CAP_PROP_POS_FRAMES, max(int(n * fraction), 0))
    ok, frame = cap.read()
    cap.release()
    if not ok:
        raise ValueError(f"clip {str(path)!r}: could not decode a frame at {fraction:.0%}")
    return cv2.cvtColor(frame, cv2.COLOR_BGR2GRAY)


def image_statistics(image: np.ndarray) -> dict[str, float]:
    """Brightness, contrast and speckle size of the non-black (fan) part of an image.

    Speckle size is the half-width at half maximum of the normalised
    autocorrelation along rows (lateral) and columns (axial), in pixels of a
    256-pixel-wide image.
    """
    img = image.astype(np.float64)
    fan = img > 8
    vals = img[fan]
    h, w = img.shape
    cy, cx = h // 2, w // 2
    patch = img[cy - h // 6 : cy + h // 6, cx - w // 6 : cx + w // 6]
    patch = patch - patch.mean()
    spec = np.abs(np.fft.fft2(patch)) ** 2
    ac = np.real(np.fft.ifft2(spec))
    ac /= ac[0, 0]

    def hwhm(line: np.ndarray) -> float:
        below = np.nonzero(line < 0.5)[0]
        return float(below[0]) if below.size else float(len(line))

    scale = 256.0 / w
    return {
        "mean": float(vals.mean()),
        "std": float(vals.std()),
        "speckle_lateral_px": hwhm(ac[0, : patch.shape[1] // 2]) * scale,
        "speckle_axial_px": hwhm(ac[: patch.shape[0] // 2, 0]) * scale,
    }


def sim_vs_real_figure(data_dir: Path, out: Path, seed: int = 0, subjects: tuple[str, ...] = ("human1", "human2", "human3", "human5")) -> Path:
    """Side-by-side figure of simulated SIP frames and real SIP frames, with statistics."""
    import cv2
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from .sim import UltrasoundWorld, get_subject

    clips = data_dir / "clips"
    if not clips.is_dir():
        raise FileNotFoundError(f"--data={str(data_dir)!r} has no clips/ folder (expected the lus-real-cc-by data set)")
    sims, reals = [], []
    for name in subjects:
        world = UltrasoundWorld(get_subject(name), seed=seed)
        sims.append((name, world.render(world.sip_pose(), 0.0).image))
    for clip in REAL_SIP_CLIPS:
        frame = read_clip_frame(clips / clip)
        reals.append((clip.split(".")[0].replace("_crop", ""), cv2.resize(frame, (256, 256), interpolation=cv2.INTER_AREA)))
    n = max(len(sims), len(reals))
    fig, axes = plt.subplots(2, n, figsize=(3.2 * n, 7.6))
    for row, items, label in ((0, sims, "simulated"), (1, reals, "real")):
        for col in range(n):
            ax = axes[row, col]
            ax.axis("off")
            if col < len(items):
                title, img = items[col]
                st = image_statistics(img)
                ax.imshow(img, cmap="gray", vmin=0, vmax=255)
                ax.set_title(
                    f"{label}: {title}\nmean {st['mean']:.0f}  std {st['std']:.0f}  "
                    f"speckle {st['speckle_lateral_px']:.1f}x{st['speckle_axial_px']:.1f} px",
                    fontsize=8,
                )
    fig.text(0.5, 0.01, REAL_CREDIT, ha="center", fontsize=7, wrap=True)
    fig.suptitle("sipnav simulator at the SIP (top) beside real longitudinal intercostal views (bottom)")
    fig.tight_layout(rect=(0, 0.03, 1, 0.96))
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return out
