"""The simulator's fused kernels (sipnav.sim._kernels) against straightforward NumPy / OpenCV references of the
same formulas: the chest's geometry, the depth-dependent lateral blur, the scan conversion of labels, and the
tissue kernel's ground truth against the geometry it is drawn from."""

from pathlib import Path

import cv2
import numpy as np
import pytest

from sipnav.sim import UltrasoundWorld, get_subject
from sipnav.sim._kernels import hertz_force, lateral_blur, normal_coordinates, scan_labels, skin_height, undeform_depth
from sipnav.sim.chest import Chest
from sipnav.sim.probe import ConvexProbe, ImageGeometry, ScanConverter


def test_scalar_geometry_matches_the_chest():
    chest = Chest(get_subject("human3"))
    rng = np.random.default_rng(0)
    u, v, z = rng.uniform(-60, 60, 200), rng.uniform(-30, 30, 200), rng.uniform(-90, 5, 200)
    ref = chest.normal_coordinates(u, v, z, 1.3)
    got = np.array([normal_coordinates(a, b, c, 1.3, chest._a_u, chest._a_v, chest._k_uv, 2) for a, b, c in zip(u, v, z)])
    np.testing.assert_allclose(got.T, np.stack(ref), rtol=0, atol=1e-9)
    np.testing.assert_allclose([skin_height(a, b, chest._a_u, chest._a_v, chest._k_uv) for a, b in zip(u, v)],
                               chest.skin_height_mm(u, v), rtol=0, atol=1e-12)
    d_obs, delta = rng.uniform(-3, 60, 200), rng.uniform(0, 4, 200)
    T, c = chest.subject.chest_wall_thickness_mm, chest.rib_compliance
    got = [undeform_depth(a, b, T, c) for a, b in zip(d_obs, delta)]
    np.testing.assert_allclose(got, chest.undeform_depth(d_obs, delta), rtol=0, atol=1e-12)


def reference_lateral(src, weights, sigmas):
    """Blend of OpenCV Gaussian blurs across the lines, one per level (what the simulator did before)."""
    out = np.zeros_like(src)
    for w, sig in zip(weights, sigmas):
        k = 2 * int(np.ceil(3 * sig)) + 1
        out += cv2.GaussianBlur(src, (1, k), sigmaX=1e-6, sigmaY=sig, borderType=cv2.BORDER_REFLECT) * w[None, :]
    return out


@pytest.mark.parametrize("sigmas", [(0.5, 1.1, 2.4, 5.0), (3.0,), (40.0, 0.3)])  # 40: wider than the 64 lines
def test_lateral_blur_matches_opencv(sigmas):
    rng = np.random.default_rng(1)
    src = rng.standard_normal((64, 96)).astype(np.float32)
    weights = rng.uniform(0, 1, (len(sigmas), 96)).astype(np.float32)
    weights[0, :20] = 0.0
    half = np.array([int(np.ceil(3 * s)) for s in sigmas])
    taps = np.zeros((len(sigmas), 2 * half.max() + 1))
    for j, s in enumerate(sigmas):
        taps[j, :2 * half[j] + 1] = cv2.getGaussianKernel(2 * half[j] + 1, s)[:, 0]
    np.testing.assert_allclose(lateral_blur(src, weights, taps, half), reference_lateral(src, weights, sigmas),
                               rtol=0, atol=2e-5)


def reference_labels(polar, converter):
    """Nearest-neighbour remap with OpenCV, then labels 1..n by increasing mean column."""
    lab = cv2.remap(polar.astype(np.float32), converter._map_x, converter._map_y, cv2.INTER_NEAREST,
                    borderMode=cv2.BORDER_CONSTANT, borderValue=0).astype(np.int64)
    values = [x for x in np.unique(lab) if x > 0]
    cols = np.broadcast_to(np.arange(lab.shape[1]), lab.shape)
    order = sorted(values, key=lambda x: cols[lab == x].mean())
    out = np.zeros(lab.shape, np.uint8)
    for n, x in enumerate(order):
        out[lab == x] = n + 1
    return out


def test_scan_labels_match_remap_and_relabel():
    probe = ConvexProbe(n_lines=64, n_samples=96)
    conv = ScanConverter(probe, ImageGeometry.for_probe(probe, 120, 100))
    polar = np.zeros((64, 96), np.int32)
    polar[40:60, 50:] = 131  # labels out of left-to-right order
    polar[5:20, 30:] = 140
    polar[22:35, 60:70] = 128
    got = scan_labels(polar, conv.nearest_index(), 1 << 12)
    np.testing.assert_array_equal(got, reference_labels(polar, conv))
    assert set(np.unique(got)) == {0, 1, 2, 3}
    with pytest.raises(ValueError, match="labels"):
        scan_labels(np.full((64, 96), 5000, np.int32), conv.nearest_index(), 1 << 12)


def test_ground_truth_follows_the_geometry():
    """The kernel's rib-shadow label is set exactly on the samples at and below each line's first rib sample
    (computed here from the chest's NumPy geometry), and the pleural-line label on the band around the pleura."""
    w = UltrasoundWorld(get_subject("human1"), seed=0)
    T = w.sip_pose()
    R, p = w.probe_in_chest(T, 0.0)
    b = w.bmode
    scan = b.polar(R, p, 0.0, np.random.default_rng(0))
    rise, _ = w.chest.breathing(0.0)
    P = b._pts @ R.T + p
    u, v, d_obs = w.chest.normal_coordinates(P[..., 0], P[..., 1], P[..., 2], rise)
    d = w.chest.undeform_depth(d_obs, scan.indentation_mm[:, None])
    s = w.subject
    k = w.chest.nearest_rib(u)
    q = ((u - w.chest.rib_centre_u_mm(k)) / (0.5 * s.rib_width_mm)) ** 2 + (
        (d - s.rib_centre_depth_mm) / (0.5 * s.rib_thickness_mm)) ** 2
    hit = np.logical_or.accumulate(q < 1.0, axis=1)
    seen = (scan.coupling > 0.5)[:, None]
    assert hit.any() and (scan.rs_label > 0).any()
    assert not ((scan.rs_label > 0) & ~(hit & seen)).any()  # shadow only where a rib is above
    pl = (np.abs(d - s.pleura_depth_mm) < b.settings.pl_mask_half_mm) & ~hit & seen
    np.testing.assert_array_equal(scan.pl_label > 0, pl)


def test_face_indentation_and_force_match_numpy():
    w = UltrasoundWorld(get_subject("human2"), seed=0)
    T = w.surface_pose(3.0, 1.0, 2.5, 0.2, tilt_y_rad=0.1)  # tilted: part of the face lifts off
    R, p = w.probe_in_chest(T, 0.2)
    rise, _ = w.chest.breathing(0.2)
    f = w.bmode._face @ R.T + p
    ref = (w.chest.skin_height_mm(f[:, 0], f[:, 1]) + rise - f[:, 2]).reshape(-1, 3)
    got = w.face_indentation_mm(T, 0.2)
    np.testing.assert_allclose(got, ref, rtol=0, atol=1e-9)
    assert (ref < 0).any() and (ref > 0).any()
    k = w.subject.tissue_stiffness
    assert w.true_force(T, 0.2) == pytest.approx(k * np.mean(np.maximum(ref, 0) ** 1.5), rel=1e-12)
    assert hertz_force(np.array([-1.0, 4.0]), 2.0) == pytest.approx(8.0)  # lifted points count, with 0
    # the force sensor's fused kernel: the indentations' Hertz force, to the bit, pressed, tilted and lifted off
    from sipnav.sim.sensors import ForceModel

    for u, delta, tilt, t in ((0.0, 2.0, 0.0, 0.0), (3.0, 2.5, 0.1, 0.2), (-8.0, 0.5, -0.2, 1.1), (5.0, -3.0, 0.0, 0.4)):
        T = w.surface_pose(u, 1.0, delta, t, tilt_y_rad=tilt)
        assert w.true_force(T, t) == ForceModel.contact_force_n(w.face_indentation_mm(T, t), k)
    assert w.true_force(w.surface_pose(5.0, 1.0, -3.0, 0.4), 0.4) == 0.0  # off the skin
    for bad in ((np.eye(4), p), (R, p[:2])):
        with pytest.raises(ValueError, match=r"R must be \(3, 3\) and p_mm \(3,\)"):
            w.bmode.face_force_n(*bad, 0.0, k)
        with pytest.raises(ValueError, match=r"R must be \(3, 3\)"):
            w.bmode.face_indentation_mm(*bad, 0.0)


def _ray_skin_distance_numpy(chest, origins, directions, rise_mm):
    """The NumPy form the kernel replaced (smallest positive root of the ray's quadratic, inf on a miss)."""
    u0, v0, z0 = origins.T
    du, dv, dz = directions.T
    au, av, k = chest._a_u, chest._a_v, chest._k_uv
    a = -au * du * du - av * dv * dv + k * du * dv
    b = -2 * au * u0 * du - 2 * av * v0 * dv + k * (u0 * dv + v0 * du) - dz
    c = chest.skin_height_mm(u0, v0) + rise_mm - z0
    with np.errstate(invalid="ignore", divide="ignore"):
        lin = np.abs(a) < 1e-12
        s_lin = -c / b
        disc = b * b - 4 * a * c
        sq = np.sqrt(np.maximum(disc, 0.0))
        r1 = (-b - sq) / (2 * a)
        r2 = (-b + sq) / (2 * a)
    cand = np.stack([np.where(lin, s_lin, r1), np.where(lin, np.inf, r2)], axis=1)
    cand[~lin & (disc < 0)] = np.inf
    cand[~np.isfinite(cand) | (cand <= 0)] = np.inf
    return cand.min(axis=1)


def test_laser_rays_hit_the_skin_where_numpy_says_to_the_bit():
    """Rays from above, from below, vertical (no quadratic term: the linear case), horizontal (grazing or missing)
    and pointing away: the kernel's distances are the NumPy form's, bit for bit, misses included; rays of another
    shape are refused (the kernel does not check them)."""
    rng = np.random.default_rng(5)
    for name in ("human1", "phantom"):
        chest = Chest(get_subject(name))
        n = 400
        origins = np.column_stack([rng.uniform(-60, 60, n), rng.uniform(-40, 40, n), rng.uniform(-30, 80, n)])
        dirs = rng.normal(size=(n, 3))
        dirs[: n // 4] = [0.0, 0.0, -1.0]  # straight down (a = 0: linear)
        dirs[n // 4: n // 2, 2] = 0.0  # horizontal: grazing or missing
        dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
        got = chest.ray_skin_distance_mm(origins, dirs, 1.3)
        ref = _ray_skin_distance_numpy(chest, origins, dirs, 1.3)
        np.testing.assert_array_equal(got, ref)
        assert np.isinf(got).any() and np.isfinite(got).sum() > n // 4
    for o, d in ((np.zeros((3, 2)), np.zeros((3, 2))), (np.zeros((3, 3)), np.zeros((1, 3))), (np.zeros(3), np.zeros(3))):
        with pytest.raises(ValueError, match=r"origins and directions must both be \(N, 3\)"):
            chest.ray_skin_distance_mm(o, d, 0.0)


GOLDEN = Path(__file__).parent / "data" / "renderer_49de544.npz"


@pytest.mark.parametrize("name, j", [("human1", 0), ("human5", 2)])
def test_frames_match_the_numpy_renderer_the_network_was_trained_on(name, j):
    """Frames of the NumPy renderer (commit 49de544, before the kernels; the shipped LUS-Net's training data came
    from it), rendered the same way here: the masks are identical and all but a few pixels (speckle cells whose
    floor() flips at round-off) equal."""
    golden = np.load(GOLDEN)
    from sipnav.defaults import DESIRED_FORCE_N

    w = UltrasoundWorld(get_subject(name), seed=3)
    u = (-12.0, 0.0, 7.0)[j]
    f = w.render(w.surface_pose(u, 2.0 * j, w.indentation_for_force(DESIRED_FORCE_N), 0.0), 0.3 * j)
    np.testing.assert_array_equal(f.pl_instances, golden[f"{name}_{j}_pl"])
    np.testing.assert_array_equal(f.rs_instances, golden[f"{name}_{j}_rs"])
    differ = f.image != golden[f"{name}_{j}_image"]
    assert differ.mean() < 1e-3, f"{differ.sum()} pixels differ"
