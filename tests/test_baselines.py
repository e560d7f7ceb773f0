"""The baselines: photometric and confidence-map servoing, the configuration baselines, the comparison command.

Small and fast: human1, oracle perception where perception is not the point, short navigations.
"""

from __future__ import annotations

import json
import math
from dataclasses import replace

import numpy as np
import pytest

from sipnav.cli import main
from sipnav.eval.baselines import METHODS, BaselineConfig, grid_cells, run_baselines
from sipnav.eval.experiment import ExperimentConfig, run_trial
from sipnav.frames import make_T, rot_y
from sipnav.nav import ControlSpec, build_navigation, make_resources
from sipnav.servo import IBVS, ServoController, StopCommand
from sipnav.servo.baselines import (
    ConfidenceGains,
    ConfidenceServo,
    ImageFeatures,
    PhotometricGains,
    PhotometricVS,
    luminance_interaction,
)
from sipnav.servo.types import Stamped
from sipnav.sim import UltrasoundWorld, get_subject
from sipnav.sim.probe import ConvexProbe, ImageGeometry, ScanConverter

PROBE = ConvexProbe()
GEOMETRY = ImageGeometry.for_probe(PROBE)
FAN = ScanConverter(PROBE, GEOMETRY).fan_mask


@pytest.fixture(scope="module")
def oracle():
    return make_resources(ExperimentConfig(perception="oracle").perception_spec())


@pytest.fixture(scope="module")
def sip_world():
    w = UltrasoundWorld(get_subject("human1"), seed=0, noise_seed=3)
    return w, w.sip_pose(3.5)


def _probe_motion(name: str, d: float) -> np.ndarray:
    """The probe moved by ``d`` along one in-plane DOF (m or rad), in its own frame."""
    if name == "vx":
        return make_T(p=np.array([d, 0.0, 0.0]))
    if name == "vz":
        return make_T(p=np.array([0.0, 0.0, d]))
    return make_T(R=rot_y(d))


# --- photometric visual servoing ------------------------------------------------------------
def _pattern(T_move: np.ndarray) -> np.ndarray:
    """A smooth float image of tissue fixed in the old probe frame, seen from the probe moved by ``T_move``:
    the pixel at probe point ``p`` sees the tissue at ``T_move p``."""
    cols, rows = np.meshgrid(np.arange(GEOMETRY.width), np.arange(GEOMETRY.height))
    x, z = GEOMETRY.pixel_to_mm(cols, rows)
    p = np.stack([x, np.zeros_like(x), z, np.full_like(x, 1000.0)], axis=-1) / 1000.0  # metres, homogeneous
    q = (p @ T_move.T)[..., :3] * 1000.0
    tx, tz = q[..., 0], q[..., 2]
    im = 120 + 50 * np.sin(2 * np.pi * tx / 23.0) * np.cos(2 * np.pi * tz / 17.0) + 30 * np.exp(
        -((tx - 8) ** 2 + (tz - 40) ** 2) / 200.0)
    return np.where(FAN, im, 0.0)


def test_luminance_interaction_matches_finite_differences_of_a_moved_synthetic_image():
    law = PhotometricVS(_pattern(np.eye(4)).astype(np.uint8), GEOMETRY, FAN)
    _, L = law.features(_pattern(np.eye(4)))
    for j, (name, d) in enumerate((("vx", 2e-4), ("vz", 2e-4), ("wy", math.radians(0.1)))):
        ds = (law.features(_pattern(_probe_motion(name, d)))[0] - law.features(_pattern(_probe_motion(name, -d)))[0]) / (2 * d)
        assert np.linalg.norm(ds - L[:, j]) < 0.03 * np.linalg.norm(L[:, j]), name


def test_luminance_interaction_rows_follow_the_textbook_point():
    # row [Ix, Iz, z Ix - x Iz]: the anatomy moves -v - w x p under the probe twist
    L = luminance_interaction(np.array([2.0]), np.array([3.0]), np.array([0.01]), np.array([0.05]))
    assert np.allclose(L, [[2.0, 3.0, 0.05 * 2.0 - 0.01 * 3.0]])


def test_luminance_interaction_predicts_the_rendered_image_under_probe_motion(sip_world):
    world, T_sip = sip_world
    T = T_sip @ make_T(p=np.array([0.004, 0.0, 0.0]))
    law = PhotometricVS(world.render(T, 0.0).image, world.geometry, world.bmode.converter.fan_mask)
    L = law.L_star
    cosines = {}
    for j, (name, d) in enumerate((("vx", 1.5e-3), ("vz", 1.5e-3), ("wy", math.radians(1.5)))):
        plus = law.features(world.render(T @ _probe_motion(name, d), 0.0).image)[0]
        minus = law.features(world.render(T @ _probe_motion(name, -d), 0.0).image)[0]
        ds = (plus - minus) / (2 * d)
        cosines[name] = float(ds @ L[:, j] / np.linalg.norm(ds) / np.linalg.norm(L[:, j]))
        assert 0.5 < np.linalg.norm(ds) / np.linalg.norm(L[:, j]) < 2.0, name
    # in plane the image moves as the tissue does; along the beam the tissue is compressed (the force changes),
    # so brightness constancy holds only roughly (the force loop owns vz anyway)
    assert cosines["vx"] > 0.85 and cosines["wy"] > 0.85 and cosines["vz"] > 0.3, cosines


def test_photometric_error_decays_from_a_small_offset(sip_world):
    world, T_sip = sip_world
    reference = UltrasoundWorld(world.subject, seed=0, noise_seed=77).render(T_sip, 0.0).image  # its own noise
    law = PhotometricVS(reference, world.geometry, world.bmode.converter.fan_mask)
    T, dt, costs = T_sip @ make_T(p=np.array([0.003, 0.0, 0.0])), 0.1, []
    for _ in range(18):  # the law closing its own loop: the probe moves by the commanded twist
        v = law.twist(world.render(T, 0.0).image)
        costs.append(law.last_cost)
        T = T @ make_T(R=rot_y(v[4] * dt), p=np.array([v[0], 0.0, v[2]]) * dt)
    off = np.linalg.solve(T_sip, T)
    # from 3 mm to the noise floor (the reference has its own noise): lam = 1.6 /s, 1.8 s
    assert abs(off[0, 3]) < 0.0003 and abs(math.degrees(math.atan2(off[0, 2], off[0, 0]))) < 0.3, off
    assert costs[-1] < 0.15 * costs[0] and abs(v[0]) < 0.001, (costs, v)


def test_photometric_navigation_reaches_the_reference_from_a_small_offset(oracle):
    spec = BaselineConfig.for_method(ExperimentConfig(duration_s=1.2, perception="oracle", offset_mm=3.0),
                                     "photometric").navigation_spec(get_subject("human1"), 0, 0)
    nav = build_navigation(spec, oracle)
    assert isinstance(nav.controller.controller.ibvs, PhotometricVS)
    # the law's reference is the protocol's reference image of the paper's metrics
    trial = run_trial(get_subject("human1"), 0, 0, oracle, ExperimentConfig(duration_s=0.05, perception="oracle",
                                                                              offset_mm=3.0), keep_frames=False)
    assert np.array_equal(nav.reference.image, trial.reference_image)
    nav.run(1.2)
    T_end = nav.kin.probe_pose(nav.robot.read_state().q)
    assert abs(np.linalg.solve(nav.T_ref, T_end)[0, 3]) < 0.0012  # from 3 mm


# --- confidence-map servoing -----------------------------------------------------------------
def _textured(dark, top_echo: bool = False) -> np.ndarray:
    """A fan of speckle with the pixels where ``dark`` is True (a function of the scan-line angle [deg] and the
    range [mm]) dark; ``top_echo``: a bright reflector above the dark part (a shadow, not a missing line)."""
    cols, rows = np.meshgrid(np.arange(GEOMETRY.width), np.arange(GEOMETRY.height))
    x, z = GEOMETRY.pixel_to_mm(cols, rows)
    phi = np.degrees(np.arctan2(x, z + PROBE.radius_mm))
    r = np.hypot(x, z + PROBE.radius_mm) - PROBE.radius_mm
    tex = np.random.default_rng(0).rayleigh(1.0, x.shape)
    im = 110 * tex * np.exp(-r / 80.0)
    mask = dark(phi, r)
    im = np.where(mask, 4 * tex, im)
    if top_echo:
        im = np.where(mask & (r < 3.0), 220.0, im)
    return np.clip(np.where(FAN, im, 0), 0, 255).astype(np.uint8)


@pytest.fixture(scope="module")
def confidence():
    return ConfidenceServo(GEOMETRY, PROBE, FAN)


@pytest.mark.parametrize("top_echo", [False, True], ids=["uncoupled side", "shadowed side"])
def test_confidence_barycentre_moves_away_from_a_dark_side_and_the_law_presses_it_in(confidence, top_echo):
    assert abs(confidence.barycentre(_textured(lambda phi, r: np.zeros_like(phi, bool)))) < math.radians(1.0)
    left = _textured(lambda phi, r: phi < -10.0, top_echo)  # the -x side dark
    right = _textured(lambda phi, r: phi > 10.0, top_echo)
    assert confidence.barycentre(left) > math.radians(4.0) and confidence.barycentre(right) < -math.radians(4.0)
    wy = confidence.twist(left)[4]
    assert wy > 0 and np.count_nonzero(confidence.twist(left)) == 1  # only w_y
    # a face point on the dark (-x) side, x < 0: dz/dt = -x w_y > 0 (pressed into the body)
    x_face = -0.02
    assert -x_face * wy > 0


def test_raw_b_mode_confidence_rates_lines_dark_from_the_face_confident():
    # why uncoupled lines are masked: MONAI's random walk sees no edge in a line without any echo
    raw = ConfidenceServo(GEOMETRY, PROBE, FAN, ConfidenceGains(uncoupled_line_level=None))
    assert raw.barycentre(_textured(lambda phi, r: phi < -10.0)) < 0


def test_confidence_law_centres_the_coupling_of_a_tilted_probe(confidence):
    # contact of a flat skin seen from the probe: normal (sin tau, 0, cos tau), face pressed 1.5 mm at its centre;
    # a scan line is dark where its face point is off the skin. A probe rotation by b turns tau into tau - b.
    tau, dt, taus = math.radians(12.0), 0.1, []
    for _ in range(12):
        def off_skin(phi, r, tau=tau):
            ph = np.radians(phi)
            x, z = PROBE.radius_mm * np.sin(ph), PROBE.radius_mm * (np.cos(ph) - 1.0)
            return np.sin(tau) * x + np.cos(tau) * z + 1.5 < 0.0

        taus.append(tau)
        tau -= confidence.twist(_textured(off_skin))[4] * dt
    assert abs(taus[-1]) < 0.4 * abs(taus[0]) and all(abs(b) <= abs(a) + 1e-9 for a, b in zip(taus, taus[1:])), \
        np.degrees(taus)


# --- no command from a missing, stale or bad image ---------------------------------------------
@pytest.fixture(scope="module")
def image_laws(sip_world):
    world, T = sip_world
    frame = world.render(T, 0.0)
    reference = world.render(T @ make_T(p=np.array([0.002, 0.0, 0.0])), 0.0).image  # 2 mm away: a non-zero error
    photometric = PhotometricVS(reference, world.geometry, world.bmode.converter.fan_mask)
    conf = ConfidenceServo(world.geometry, world.config.probe, world.bmode.converter.fan_mask)
    return {"photometric": photometric, "confidence": conf}, frame.image


@pytest.mark.parametrize("name", ["photometric", "confidence"])
def test_image_laws_give_no_motion_from_a_missing_stale_or_bad_image(image_laws, name):
    laws, image = image_laws
    law = laws[name]
    ok = law.update(Stamped(1.0, ImageFeatures({}, image)), 1.02)
    assert ok.valid and np.linalg.norm(ok.twist) > 0 and ok.twist[[1, 3, 5]].tolist() == [0, 0, 0]
    cases = {
        "missing": (None, False),
        "stale": (Stamped(1.0, ImageFeatures({}, image)), False),
        "future": (Stamped(1.5, ImageFeatures({}, image)), True),
        "no image": (Stamped(1.0, {"pl": (np.zeros(3), np.zeros(3))}), True),
        "wrong size": (Stamped(1.0, ImageFeatures({}, image[:100])), True),
        "blank": (Stamped(1.0, ImageFeatures({}, np.full_like(image, 5))), False),
    }
    for case, (features, fault) in cases.items():
        now = 1.2 if case == "stale" else 1.02
        out = law.update(features, now)
        assert not out.valid and not np.any(out.twist) and out.fault == fault, (case, out)
    # one evaluation per frame at 1 kHz, but freshness judged at every step
    frame = Stamped(2.0, ImageFeatures({}, image))
    first = law.update(frame, 2.001)
    assert law.update(frame, 2.05) is first and not law.update(frame, 2.2).valid


def test_controller_with_an_image_law_stops_on_a_stale_image(image_laws):
    from sipnav.robot import PandaKinematics
    from sipnav.robot.interface import RobotState
    from sipnav.robot.panda import PANDA_READY_Q

    laws, image = image_laws
    kin = PandaKinematics()
    ctl = ServoController(kin, None, None, laws["photometric"])
    state = RobotState(t=1.2, q=np.array(PANDA_READY_Q, float), dq=np.zeros(7))
    assert isinstance(ctl.step(1.2, state, features=Stamped(1.0, ImageFeatures({}, image))), StopCommand)
    assert isinstance(ctl.step(1.2, state, features=None), StopCommand)


class _Steps:
    """Records, per control step, the stamp of the features the controller got and the laws it used."""

    def __init__(self):
        self.steps = []

    def on_step(self, loop, t, state, T, lasers, force, features, cmd):
        self.steps.append((t, None if features is None else features.t, getattr(cmd, "laws", {})))


def test_a_frame_outage_gives_no_in_plane_motion_from_the_image_law(oracle):
    from sipnav.sim.faults import Fault, FaultSchedule

    cfg = BaselineConfig.for_method(ExperimentConfig(duration_s=0.8, perception="oracle", offset_mm=4.0), "photometric")
    spec = cfg.navigation_spec(get_subject("human1"), 0, 0)
    spec = replace(spec, world=replace(spec.world, faults=FaultSchedule((Fault("frame_drop", 0.3, 0.3),))))
    rec = _Steps()
    nav = build_navigation(spec, oracle, [rec])
    nav.run(0.8)
    moved_in_outage = moved_before = 0
    for t, stamp, laws in rec.steps:
        ibvs = laws.get("ibvs")
        twist = np.zeros(6) if ibvs is None else ibvs.twist
        if stamp is None or t - stamp > cfg.limits.image_timeout_s:
            assert not np.any(twist), t  # no image, no in-plane command
            moved_in_outage += 1
        elif t < 0.3 and np.any(twist):
            moved_before += 1
    assert moved_in_outage > 50 and moved_before > 50


# --- the configuration baselines -------------------------------------------------------------
def _run(method: str, oracle, start_kw: dict, duration: float = 0.5):
    from sipnav.nav import StartPose

    base = ExperimentConfig(duration_s=duration, perception="oracle", offset_mm=6.0, start=StartPose(**start_kw))
    cfg = BaselineConfig.for_method(base, method)
    rec = _Steps()
    nav = build_navigation(cfg.navigation_spec(get_subject("human1"), 0, 0), oracle, [rec])
    nav.run(duration)
    return nav, rec


def test_no_asee_never_uses_the_normal_law(oracle):
    nav, rec = _run("no-asee", oracle, {"tilt_outplane_deg": 4.0})
    assert nav.controller.controller.normal is None
    assert all(not np.any(laws["normal"].twist) for _, _, laws in rec.steps if "normal" in laws)
    nav_ref, rec_ref = _run("lusnet", oracle, {"tilt_outplane_deg": 4.0})
    assert any(np.any(laws["normal"].twist) for _, _, laws in rec_ref.steps if "normal" in laws)
    T, T_ref = (n.kin.probe_pose(n.robot.read_state().q) for n in (nav, nav_ref))
    assert not np.allclose(T, T_ref, atol=1e-4)


def test_pl_only_never_uses_the_rib_shadows(oracle):
    cfg = BaselineConfig.for_method(ExperimentConfig(perception="oracle"), "pl-only")
    gains = cfg.navigation_spec(get_subject("human1"), 0, 0).control.ibvs
    assert gains.weights == {"pl": 1.0, "rs": 0.0}
    ibvs = IBVS(gains)
    p, p_star = np.array([0.004, 0.0, 0.03]), np.array([0.0, 0.0, 0.031])
    rs = (np.array([0.02, 0.0, 0.02]), np.array([0.01, 0.0, 0.02]))
    assert not ibvs.update(Stamped(0.0, {"rs": rs}), 0.0).valid  # RS alone: no anatomy to servo on
    both = ibvs.update(Stamped(0.0, {"pl": (p, p_star), "rs": rs}), 0.0).twist
    assert np.allclose(both, IBVS(gains).class_twist(p, p_star))
    nav, rec = _run("pl-only", oracle, {})
    for _, _, laws in rec.steps:
        assert laws.get("ibvs") is None or laws["ibvs"].valid
    nav_ref, _ = _run("lusnet", oracle, {})
    T, T_ref = (n.kin.probe_pose(n.robot.read_state().q) for n in (nav, nav_ref))
    assert not np.allclose(T, T_ref, atol=1e-5)


def test_eq5_as_printed_oracle_and_image_laws_are_configured():
    base = ExperimentConfig(perception="lusnet")
    assert BaselineConfig.for_method(base, "eq5-as-printed").perception_spec().tie_mm == 0.0
    assert BaselineConfig.for_method(base, "lusnet").perception_spec().tie_mm == base.tie_mm
    assert BaselineConfig.for_method(base, "oracle").perception == "oracle"
    subject = get_subject("human1")
    for method, law in (("photometric", "photometric"), ("confidence", "confidence"), ("lusnet", "ibvs")):
        assert BaselineConfig.for_method(base, method).navigation_spec(subject, 0, 0).control.image_law == law
    with pytest.raises(ValueError, match="method"):
        BaselineConfig.for_method(base, "nope")
    with pytest.raises(ValueError, match="image_law"):
        ControlSpec(image_law="nope")
    with pytest.raises(ValueError, match="sigma_mm"):
        PhotometricGains(sigma_mm=0.0)
    with pytest.raises(ValueError, match="n_lines"):
        ConfidenceGains(n_lines=2)
    assert [c["x_frac"] for c in grid_cells()] == [0.2, 0.3, 0.4] and len(grid_cells("capture")) > 10


def test_confidence_navigation_rotates_only(oracle):
    nav, rec = _run("confidence", oracle, {}, duration=0.4)
    assert isinstance(nav.controller.controller.ibvs, ConfidenceServo)
    used = [laws["ibvs"].twist for _, _, laws in rec.steps if "ibvs" in laws]
    assert used and all(tw[0] == 0 and tw[2] == 0 for tw in used)


# --- the comparison command ------------------------------------------------------------------
def test_baselines_command_writes_the_table(tmp_path):
    out = tmp_path / "bl"
    rc = main(["baselines", "--subjects", "human1", "--methods", "lusnet,no-asee,photometric,confidence", "--x-frac", "0.2",
               "--duration-s", "0.3", "--workers", "1", "--perception", "oracle", "--out", str(out)])
    assert rc == 0
    md = (out / "baselines.md").read_text()
    for m in ("lusnet", "no-asee", "photometric", "confidence"):
        assert f"| {m} | oracle |" in md
    data = json.loads((out / "baselines.json").read_text())
    assert len(data["rows"]) == 4 and {s["method"] for s in data["summary"]} == {"lusnet", "no-asee", "photometric",
                                                                                  "confidence"}
    assert (out / "baselines.csv").read_text().count("\n") == 5 and (out / "baselines.png").stat().st_size > 1000
    assert main(["baselines", "--methods", "nope", "--out", str(out)]) == 2


def test_run_baselines_rejects_bad_input():
    with pytest.raises(ValueError, match="methods"):
        run_baselines([get_subject("human1")], ["nope"])
    with pytest.raises(ValueError, match="subjects"):
        run_baselines([], list(METHODS))
