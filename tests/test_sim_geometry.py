"""Probe geometry, pixel <-> mm mapping and anatomy placement in the simulated images."""

import numpy as np
import pytest

from sipnav.frames import make_T
from sipnav.sim import ConvexProbe, ImageGeometry, UltrasoundWorld
from sipnav.sim.probe import ScanConverter


def test_pixel_mm_round_trip():
    geo = ImageGeometry.for_probe(ConvexProbe(), 256, 200)
    rng = np.random.default_rng(0)
    col = rng.uniform(-0.5, 255.5, 500)
    row = rng.uniform(-0.5, 199.5, 500)
    x, z = geo.pixel_to_mm(col, row)
    c2, r2 = geo.mm_to_pixel(x, z)
    np.testing.assert_allclose(c2, col, atol=1e-9)
    np.testing.assert_allclose(r2, row, atol=1e-9)
    # The fan's extreme points land on the image border.
    x0, x1, z0, z1 = ConvexProbe().fan_bounds_mm()
    c, r = geo.mm_to_pixel(np.array([x0, x1]), np.array([z0, z1]))
    np.testing.assert_allclose(c, [-0.5, 255.5])
    np.testing.assert_allclose(r, [-0.5, 199.5])


def test_scan_conversion_places_samples_where_the_geometry_says():
    probe = ConvexProbe()
    geo = ImageGeometry.for_probe(probe)
    conv = ScanConverter(probe, geo)
    polar = np.zeros((probe.n_lines, probe.n_samples), np.float32)
    line, sample = 100, 150
    polar[line - 1 : line + 2, sample - 1 : sample + 2] = 255
    img = conv.image(polar)
    rows, cols = np.nonzero(img > 100)
    x, z = geo.pixel_to_mm(cols.mean(), rows.mean())
    expect = probe.sample_points_mm()[line, sample]
    assert abs(x - expect[0]) < 1.0 and abs(z - expect[2]) < 1.0


def _centroid_mm(world, mask):
    rows, cols = np.nonzero(mask)
    return world.geometry.pixel_to_mm(cols.mean(), rows.mean())


def test_sip_pl_centred_and_rib_shadows_symmetric(world):
    frame = world.render(world.sip_pose(), 0.0)
    assert frame.pl_mask.any() and frame.rs_mask.any()
    # PL instance in the middle (the intercostal space under the probe) is centred.
    pl_ids = [i for i in np.unique(frame.pl_instances) if i]
    xs = [_centroid_mm(world, frame.pl_instances == i)[0] for i in pl_ids]
    centre = min(xs, key=abs)
    assert abs(centre) < 1.0
    # The two rib shadows flanking it are mirror images.
    rs_ids = [i for i in np.unique(frame.rs_instances) if i]
    rs_x = sorted((_centroid_mm(world, frame.rs_instances == i)[0] for i in rs_ids), key=abs)[:2]
    assert rs_x[0] * rs_x[1] < 0
    assert abs(rs_x[0] + rs_x[1]) < 1.0
    # Where they start, the shadows sit where the ribs are: at +-d_rib/2 along the skin, drawn
    # towards the axis by the chest's curvature at the ribs' depth (deeper they fan out with the beams).
    at_ribs = _shadow_centres_at_rib(world, frame)
    central = sorted(at_ribs, key=abs)[:2]
    s = world.subject
    half = s.rib_spacing_mm / 2
    expected = half - s.chest_wall_thickness_mm * half / s.skin_radius_cc_mm
    np.testing.assert_allclose(sorted(np.abs(central)), expected, atol=1.0)


def _shadow_centres_at_rib(world, frame, band_mm=3.0):
    """Lateral centre [mm] of each rib shadow where it starts (the rib's surface)."""
    out = []
    band = int(round(band_mm / world.geometry.dz_mm))
    for i in np.unique(frame.rs_instances):
        if i == 0:
            continue
        rows, cols = np.nonzero(frame.rs_instances == i)
        top = rows.min()
        sel = rows <= top + band
        out.append(float(world.geometry.pixel_to_mm(cols[sel].mean(), 0)[0]))
    return np.array(sorted(out))


def test_moving_probe_along_x_moves_rib_shadows_the_other_way(world):
    T0 = world.sip_pose()
    T1 = T0 @ make_T(p=np.array([0.005, 0.0, 0.0]))  # +5 mm along the probe's x
    a = _shadow_centres_at_rib(world, world.render(T0))
    b = _shadow_centres_at_rib(world, world.render(T1))
    # match each shadow of the first frame to the nearest one shifted by -5 mm
    shifts = [b[np.argmin(np.abs(b - (x - 5.0)))] - x for x in a if -30 < x < 30]  # fully in view
    assert len(shifts) >= 2
    np.testing.assert_allclose(shifts, -5.0, atol=0.5)


def _chest_wall(world):
    """Index of the chest wall between the skin line and the ribs, central columns."""
    geo = world.geometry
    r0 = int(geo.mm_to_pixel(0, 4.0)[1])
    r1 = int(geo.mm_to_pixel(0, world.subject.chest_wall_thickness_mm - 5.0)[1])
    c0, c1 = int(geo.mm_to_pixel(-12.0, 0)[0]), int(geo.mm_to_pixel(12.0, 0)[0])
    return np.s_[r0:r1, c0:c1]


def _ncc(a, b):
    a = a.astype(float) - a.mean()
    b = b.astype(float) - b.mean()
    return float((a * b).sum() / np.sqrt((a * a).sum() * (b * b).sum()))


def test_same_seed_same_image_other_seed_other_speckle(human1):
    w0 = UltrasoundWorld(human1, seed=0)
    w0b = UltrasoundWorld(human1, seed=0)
    w1 = UltrasoundWorld(human1, seed=1)
    T = w0.sip_pose()
    a, b, c = w0.render(T, 0.1), w0b.render(T, 0.1), w1.render(T, 0.1)
    np.testing.assert_array_equal(a.image, b.image)
    np.testing.assert_array_equal(a.pl_instances, c.pl_instances)  # same anatomy
    wall = _chest_wall(w0)
    r_same = _ncc(a.image[wall], b.image[wall])
    r_other = _ncc(a.image[wall], c.image[wall])
    assert r_same == pytest.approx(1.0)
    assert r_other < 0.7, f"other seed should give other speckle, got r={r_other:.2f}"


def test_speckle_is_fixed_in_tissue_and_decorrelates_with_motion(world):
    T = world.sip_pose()
    wall = _chest_wall(world)
    img = lambda dx: world.render(T @ make_T(p=np.array([dx, 0.0, 0.0])), 0.0).image[wall]
    ref = img(0.0)
    ncc = _ncc
    same = ncc(ref, img(0.0))
    near = ncc(ref, img(0.0005))
    far = ncc(ref, img(0.004))
    assert same == pytest.approx(1.0)
    # Speckle decorrelates over about the beam's width: a 0.5 mm move keeps much of it (the lateral FWHM is
    # 1.3-3 mm), a 4 mm move little (the fasciae, which stay, keep it above 0).
    assert near > 0.5 and far < 0.5 and near > far + 0.15, (near, far)


def test_lifted_probe_loses_echo_and_one_sided_lift_darkens_one_side(world):
    T = world.sip_pose()
    lifted = world.render(T @ make_T(p=np.array([0.0, 0.0, -0.02])))
    assert lifted.coupling == 0.0
    touching = world.render(T)
    assert lifted.image.mean() < 0.3 * touching.image.mean()
    assert not lifted.pl_mask.any() and not lifted.rs_mask.any()
    from sipnav.frames import rot_y
    # Rotating about +y lifts the +x end of the convex face off the skin.
    tilted = world.render(T @ make_T(rot_y(np.radians(12))), keep_polar=True)
    h, w = tilted.image.shape
    left, right = tilted.image[:, : w // 4].mean(), tilted.image[:, 3 * w // 4 :].mean()
    assert 0.0 < tilted.coupling < 1.0
    assert tilted.polar.coupling[:10].min() == 1.0 and tilted.polar.coupling[-10:].max() == 0.0
    assert right < 0.6 * left
