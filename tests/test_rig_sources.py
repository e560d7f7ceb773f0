"""Image sources of a rig: OpenIGTLink, clips, geometry from the stream or the fan; perception on any geometry."""

from __future__ import annotations

import socket
import time

import cv2
import numpy as np
import pytest

from sipnav.nav.perception import LUSNetPerception, OraclePerception
from sipnav.rig.igtl import IGTLImageServer, IGTLImageSource, geometry_from_matrix, geometry_matrix
from sipnav.rig.sources import ClipSource, geometry_from_fan, scanner_frame
from sipnav.sim import UltrasoundWorld, get_subject
from sipnav.sim.probe import ImageGeometry

pytest.importorskip("pyigtl")


@pytest.fixture(scope="module")
def frame():
    w = UltrasoundWorld(get_subject("human1"), seed=0)
    return w.render(w.surface_pose(0.0, 0.0, w.indentation_for_force(3.5, 0.0)))


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_the_geometry_matrix_round_trips_and_a_rotated_one_is_not_taken():
    g = ImageGeometry(width=300, height=200, x_min_mm=-40.0, x_max_mm=41.0, z_min_mm=-3.0, z_max_mm=97.0)
    assert geometry_from_matrix(geometry_matrix(g), (200, 300)) == pytest.approx(g) or \
        geometry_from_matrix(geometry_matrix(g), (200, 300)).x_max_mm == pytest.approx(41.0)
    back = geometry_from_matrix(geometry_matrix(g), (200, 300))
    for key in ("x_min_mm", "x_max_mm", "z_min_mm", "z_max_mm"):
        assert getattr(back, key) == pytest.approx(getattr(g, key), abs=1e-9)
    rotated = geometry_matrix(g)
    rotated[:3, :3] = rotated[:3, :3] @ cv2.Rodrigues(np.array([0.0, 0.2, 0.0]))[0]
    assert geometry_from_matrix(rotated, (200, 300)) is None
    assert geometry_from_matrix(np.eye(4), (200, 300)) is None  # an image frame not calibrated to the probe


def test_frames_cross_openigtlink_with_their_stamp_and_geometry(frame):
    port = free_port()
    server = IGTLImageServer(port)
    source = IGTLImageSource("127.0.0.1", port)
    try:
        assert source.wait_connected(5.0)
        deadline = time.time() + 5
        while not server.connected and time.time() < deadline:
            time.sleep(0.01)
        assert source.render() is None  # nothing sent yet: no frame, not a repeat
        t0 = time.time()
        assert server.send(frame.image, t0, frame.geometry)
        got = None
        while got is None and time.time() < deadline:
            got = source.render()
            time.sleep(0.005)
        assert got is not None and got.t == pytest.approx(t0, abs=1e-6)
        assert np.array_equal(got.image, frame.image)
        for key in ("x_min_mm", "x_max_mm", "z_min_mm", "z_max_mm"):
            assert getattr(got.geometry, key) == pytest.approx(getattr(frame.geometry, key), abs=1e-4)
        assert source.render() is None  # delivered once
        server.send(frame.image, t0 - 1.0, frame.geometry)  # an older stamp is no new frame
        time.sleep(0.2)
        assert source.render() is None and source.refused == 1
    finally:
        source.close()
        server.close()


def test_a_server_with_no_client_queues_nothing(frame):
    server = IGTLImageServer(free_port())
    try:
        assert server.send(frame.image, time.time(), frame.geometry) is False and server.sent == 0
    finally:
        server.close()


def test_geometry_from_the_fan_matches_the_simulators(frame):
    """The simulator's frame on square pixels (as a scanner's are), with its fan found in the pixels and the
    probe's face radius known, gets the simulator's own pixel <-> probe-frame mapping back: scale within 3 %,
    positions within 2.5 mm (the fan's fitted apex is off by about 2 px and the scale by 1 %; a calibration
    does better)."""
    from sipnav.perception.fan import detect_fan

    g0 = frame.geometry
    width = int(round(g0.width * g0.dx_mm / g0.dz_mm))
    image = cv2.resize(frame.image, (width, g0.height), interpolation=cv2.INTER_LINEAR)
    g = ImageGeometry(width, g0.height, g0.x_min_mm, g0.x_max_mm, g0.z_min_mm, g0.z_max_mm)
    fan = detect_fan(image)
    probe = UltrasoundWorld(get_subject("human1")).config.probe
    found = geometry_from_fan(fan, face_radius_mm=probe.radius_mm)
    assert found.dx_mm == pytest.approx(g.dx_mm, rel=0.03) and found.dz_mm == pytest.approx(g.dz_mm, rel=0.03)
    for col, row in ((width // 2, 40), (width // 5, 200), (4 * width // 5, 120)):
        x0, z0 = g.pixel_to_mm(col, row)
        x1, z1 = found.pixel_to_mm(col, row)
        assert abs(x1 - x0) < 2.5 and abs(z1 - z0) < 2.5, (col, row, x0, x1, z0, z1)


def test_a_clip_plays_at_its_frame_rate_never_repeats_and_ends(tmp_path, frame):
    folder = tmp_path / "clip"
    folder.mkdir()
    for i in range(5):
        cv2.imwrite(str(folder / f"f{i:02d}.png"), np.roll(frame.image, i, axis=1))
    now = [100.0]
    src = ClipSource(folder, fps=10.0, geometry=frame.geometry, clock=lambda: now[0])
    first = src.render()
    assert first is not None and first.t == 100.0
    assert src.render() is None  # same instant: nothing new
    now[0] = 100.25
    f = src.render()
    assert f is not None and f.t == pytest.approx(100.2) and np.array_equal(f.image, np.roll(frame.image, 2, axis=1))
    now[0] = 101.0
    assert src.render() is None  # past the end: the stream stops (and goes stale), it does not loop
    with pytest.raises(FileNotFoundError, match="path"):
        ClipSource(tmp_path / "missing")
    with pytest.raises(ValueError, match="fps"):
        ClipSource(folder, fps=0)


def test_scanner_frames_carry_no_truth_and_the_oracle_refuses_them(frame):
    f = scanner_frame(frame.image, 1.0, frame.geometry)
    assert not f.pl_instances.any() and np.isnan(f.T_base_probe).all()
    with pytest.raises(ValueError, match="no ground truth"):
        OraclePerception()(f)
    with pytest.raises(ValueError, match="geometry is"):
        scanner_frame(frame.image[:, :100], 1.0, frame.geometry)
    with pytest.raises(ValueError, match="t="):
        scanner_frame(frame.image, float("nan"), frame.geometry)


def test_perception_on_a_finer_scanner_grid_finds_the_same_anatomy(frame):
    """A frame at twice the resolution (its geometry says so) is resampled onto the network's grid in mm:
    the same centroids, in mm, as the simulator's own frame."""
    per = LUSNetPerception()
    native = per(frame)
    big = cv2.resize(frame.image, (512, 512), interpolation=cv2.INTER_LINEAR)
    g = frame.geometry
    fine = scanner_frame(big, 0.0, ImageGeometry(512, 512, g.x_min_mm, g.x_max_mm, g.z_min_mm, g.z_max_mm))
    scaled = per(fine)
    for cls in ("pl", "rs"):
        a, b = native.centroids[cls], scaled.centroids[cls]
        assert len(a) == len(b) and len(a) > 0, cls
        assert np.abs(np.sort(a, axis=0) - np.sort(b, axis=0)).max() < 1.0, cls  # mm


class FakeScreen:
    """Stands in for mss: BGRA pixels of a region, and a display that can go away."""

    def __init__(self, image):
        self.image, self.calls, self.fail = image, [], False

    def grab(self, region):
        self.calls.append(region)
        if self.fail:
            raise RuntimeError("XGetImage() failed")
        bgra = np.dstack([self.image] * 3 + [np.full_like(self.image, 255)])
        return bgra[region["top"]:region["top"] + region["height"], region["left"]:region["left"] + region["width"]]


def test_a_screen_region_is_grabbed_at_its_rate_and_a_lost_display_is_no_frame(frame):
    from sipnav.rig.sources import ScreenSource

    now = [10.0]
    screen = FakeScreen(frame.image)
    g = frame.geometry
    src = ScreenSource((0, 0, 256, 256), fps=20.0, geometry=g, latency_s=0.05, clock=lambda: now[0], grabber=screen)
    f = src.render()
    assert f is not None and f.t == pytest.approx(9.95) and np.array_equal(f.image, frame.image)
    assert screen.calls[-1] == {"left": 0, "top": 0, "width": 256, "height": 256}
    now[0] = 10.02
    assert src.render() is None  # within the period
    now[0] = 10.06
    screen.fail = True
    assert src.render() is None and src.errors == 1
    with pytest.raises(ValueError, match="region"):
        ScreenSource((0, 0, 8, 8), grabber=screen)


def test_a_calibration_gives_the_geometry_of_any_frame_size(frame):
    g = frame.geometry

    def calibration(shape):
        return ImageGeometry(shape[1], shape[0], g.x_min_mm, g.x_max_mm, g.z_min_mm, g.z_max_mm)

    now = [0.0]
    screen = FakeScreen(cv2.resize(frame.image, (300, 300)))
    from sipnav.rig.sources import ScreenSource

    f = ScreenSource((0, 0, 300, 300), clock=lambda: now[0], grabber=screen, calibration=calibration).render()
    assert (f.geometry.width, f.geometry.height) == (300, 300) and f.geometry.x_min_mm == g.x_min_mm
