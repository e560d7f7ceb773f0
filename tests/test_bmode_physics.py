"""Image formation like a scanner's: the point-spread function sets the speckle grain, the beam softens shadow
edges, the pleural line is thin; domain randomisation keeps the masks exact."""

from dataclasses import replace

import numpy as np

from sipnav.sim import UltrasoundWorld, get_subject
from sipnav.sim.bmode import BModeSettings
from sipnav.sim.world import WorldConfig


def polar(settings=None, subject="human1", seed=0):
    w = UltrasoundWorld(get_subject(subject), seed=seed, config=WorldConfig(bmode=settings or BModeSettings()))
    return w, w.render(w.sip_pose(), 0.0, keep_polar=True).polar


def grain(x, axis):
    """Half-width at half maximum of the autocorrelation along an axis, in samples (lines or samples), of the
    speckle only (the tissue's slow texture removed by a high-pass)."""
    import cv2

    x = x - cv2.GaussianBlur(x, (0, 0), 6.0)
    f = np.fft.rfft(x, n=2 * x.shape[axis], axis=axis)
    ac = np.fft.irfft(f * np.conj(f), axis=axis).mean(axis=1 - axis)[: x.shape[axis]]
    ac = ac / ac[0]
    k = int(np.argmax(ac < 0.5))
    return k - 1 + (ac[k - 1] - 0.5) / (ac[k - 1] - ac[k])


def wall_patch(world, scan):
    """Speckle of the muscle layer, away from the fasciae, in the middle of the sector."""
    L, S = scan.intensity.shape
    r = world.bmode._ranges
    T = world.subject.chest_wall_thickness_mm
    rows = slice(int(0.3 * L), int(0.7 * L))
    cols = (r > 0.55 * T) & (r < 0.8 * T)
    return scan.intensity[rows][:, cols].astype(float)


def test_a_wider_beam_and_a_longer_pulse_give_coarser_speckle():
    w, _ = polar()
    wall = 0.7 * w.subject.chest_wall_thickness_mm
    base = BModeSettings(speckle_reduction=0.0, focus_mm=wall, aperture_mm=12.0)  # focused on the muscle
    w, ref = polar(base)
    _, wide = polar(replace(base, aperture_mm=4.0))  # small aperture: wide beam at the focus
    _, long = polar(replace(base, bandwidth=0.15))  # narrow band: long pulse
    g_ref, g_wide, g_long = wall_patch(w, ref), wall_patch(w, wide), wall_patch(w, long)
    assert grain(g_wide, 0) > 1.3 * grain(g_ref, 0)  # across the lines
    assert grain(g_long, 1) > 1.3 * grain(g_ref, 1)  # along the lines
    assert abs(grain(g_wide, 1) / grain(g_ref, 1) - 1) < 0.25  # the pulse did not change


def test_the_beam_is_narrowest_at_the_focus():
    w, _ = polar(BModeSettings(focus_mm=50.0))
    r, fwhm = w.bmode._ranges, w.bmode.lateral_fwhm_mm
    assert abs(r[np.argmin(fwhm)] - 50.0) < 2.0 and fwhm[0] > 1.5 * fwhm.min() and fwhm[-1] > fwhm.min()


def test_shadow_edges_are_soft_and_the_pleural_line_thin():
    w, scan = polar(BModeSettings(speckle_reduction=0.0))
    I, rs = scan.intensity, scan.rs_label > 0
    r = w.bmode._ranges
    s = int(np.argmin(np.abs(r - (w.subject.pleura_depth_mm + 15.0))))  # 15 mm below the pleura
    col = I[:, s - 3:s + 4].mean(axis=1)
    starts = np.nonzero(rs[1:, s] & ~rs[:-1, s])[0] + 1  # lines where a shadow begins at that depth
    interior = [e for e in starts if 8 <= e < len(col) - 8 and not rs[e - 6:e].any()
                and col[e - 6:e - 2].mean() > 40]  # an interior rib, lit tissue before it
    edge = int(interior[0])
    step = col[edge - 4:edge + 5]
    assert col[edge + 4] < col[edge - 4]  # darker inside the shadow
    rise = np.abs(np.diff(step))
    assert rise.max() < 0.8 * (step.max() - step.min())  # no razor edge: the change spreads over several lines
    # the pleural line: bright, and thin along the beam (a few samples at 0.39 mm)
    pl = scan.pl_label > 0
    line = int(np.nonzero(pl.any(axis=1))[0].mean())
    prof = I[line]
    peak = int(np.argmax(np.where(pl[line], prof, 0)))
    above = prof[peak] - 0.5 * (prof[peak] - np.median(prof[max(peak - 20, 0):peak - 5]))
    width = np.count_nonzero(prof[peak - 8:peak + 9] >= above)
    assert prof[peak] > np.median(prof[max(peak - 20, 0):peak - 5]) + 30 and width <= 8


def test_randomised_generation_varies_the_scanner_and_keeps_masks_in_the_visible_fan(tmp_path):
    from sipnav.lusnet.data import load_sample, read_manifest
    from sipnav.lusnet.generate import ScannerSampling, generate_dataset

    sampling = ScannerSampling(chunk=1, p_default=0.0, p_crop=1.0, p_text=0.0, p_jpeg=0.0)
    generate_dataset([get_subject("train1")], tmp_path / "a", 4, seed=1, scanner=sampling, progress=False)
    generate_dataset([get_subject("train1")], tmp_path / "b", 4, seed=1, scanner=sampling, progress=False)
    fans = []
    for sa, sb in zip(read_manifest(tmp_path / "a"), read_manifest(tmp_path / "b")):
        img, masks = load_sample(sa)
        np.testing.assert_array_equal(img, load_sample(sb)[0])  # reproducible for a seed
        assert img.shape == (256, 256)  # on the network's grid whatever the probe
        blank_rows, blank_cols = ~img.any(axis=1), ~img.any(axis=0)  # cropped away (or outside every fan)
        assert not masks[:, blank_rows].any() and not masks[:, :, blank_cols].any()
        fans.append((img > 0).sum())
    assert np.ptp(fans) > 0.05 * np.mean(fans)  # other probes, other fans
