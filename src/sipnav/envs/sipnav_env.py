"""``sipnav/SipNav-v0``: SIP navigation as a Gymnasium environment.

Physics / task / environment: :class:`~sipnav.sim.UltrasoundWorld` is the body and
its sensors, :class:`~sipnav.robot.SimulatedRobot` the arm, :class:`~sipnav.nav.ClosedLoop`
steps them at the 1 kHz base rate with sipnav's sensor timing (force every step,
lasers every 20, images every 33). This module is the task: what the agent observes,
what its action commands, the reward and when an episode ends. The agent's action is
the fused twist of a :class:`~sipnav.envs.command.TwistCommandController` under the real
:class:`~sipnav.servo.Supervisor`, so every safety rule of a sipnav navigation applies
to it unchanged.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from ..defaults import CONTROL_DT_S, TARGETS, Targets
from ..frames import pose_error
from ..nav.build import Resources, build_world, make_resources
from ..nav.perception import OraclePerception
from ..nav.session import ClosedLoop
from ..nav.spec import PERCEPTION_KINDS, ControlSpec, NavigationSpec, PerceptionSpec, StartPose, TimingSpec, WorldSpec
from ..robot.sim_robot import SimulatedRobot
from ..servo.controller import JointVelocityCommand, StopCommand
from ..servo.supervisor import State, Supervisor, SupervisorLimits
from ..sim.probe import ImageGeometry
from ..sim.subject import Subject, get_subject
from ..sim.world import Frame, WorldConfig
from .command import TwistCommandController

__all__ = ["CLASSES", "HUMANS", "RewardWeights", "SipNavEnv"]

#: The five humans of the paper's Table II (the navigation experiment's subjects).
HUMANS = ("human1", "human2", "human3", "human4", "human5")
#: Anatomy classes of the ``features`` observation, in row order.
CLASSES = ("pl", "rs")
#: Bound of the ``force`` observation [N] (readings beyond it are clipped; the hard limit is 12 N).
FORCE_BOUND_N = 100.0
#: Bound of the ``features`` observation [m] (probe-frame x and z of image points lie well within it).
FEATURE_BOUND_M = 1.0


@dataclass(frozen=True)
class RewardWeights:
    """Terms of the reward (see :class:`SipNavEnv`).

    Attributes
    ----------
    trans_per_mm: cost per mm of translational error to the static reference (SIP) pose.
    rot_per_deg: cost per degree of rotational error to it.
    force_per_n: cost per N of ``|true force - desired force|``.
    success_bonus: reward on reaching the SIP (the step that terminates the episode).
    abort_penalty: cost of a supervisor abort (or an arm reflex), on top of the step cost for
        every step left to the time limit (so ending an episode early by an abort never pays).
    """

    trans_per_mm: float = 0.1
    rot_per_deg: float = 0.1
    force_per_n: float = 0.1
    success_bonus: float = 10.0
    abort_penalty: float = 10.0

    def __post_init__(self) -> None:
        for key, v in vars(self).items():
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v < 0:
                raise ValueError(f"RewardWeights: {key}={v!r} must be a finite number >= 0")

    def step_cost(self, trans_mm: float, rot_deg: float, force_error_n: float) -> float:
        """The (non-negative) cost of one step at this pose error [mm, deg] and force error [N]."""
        return self.trans_per_mm * trans_mm + self.rot_per_deg * rot_deg + self.force_per_n * abs(force_error_n)


class _FrameTap:
    """The image source of the loop: renders like the world and keeps the latest frame (the observation's)."""

    def __init__(self, world) -> None:
        self.world = world
        self.frame: Frame | None = None

    def render(self, T_base_probe: np.ndarray, t: float) -> Frame | None:
        frame = self.world.render(T_base_probe, t)
        if frame is not None:
            self.frame = frame
        return frame


class _LatestReadings:
    """Loop observer: the latest force and laser readings and the latest command."""

    def __init__(self) -> None:
        self.force = None
        self.lasers = None
        self.cmd = None

    def on_step(self, loop, t, state, T_base_probe, lasers, force, features, cmd) -> None:
        self.force, self.lasers, self.cmd = force, lasers, cmd


class _AnatomyWatch:
    """The supervisor's anatomy watchdog input: ground-truth instances of the simulated frame (no network)."""

    def __init__(self, oracle: OraclePerception) -> None:
        self.oracle = oracle
        self.last: tuple[Frame, object] | None = None

    def __call__(self, frame: Frame):
        result = self.oracle(frame)
        self.last = (frame, result)
        return result


def _subjects(value) -> tuple[Subject, ...]:
    items = [value] if isinstance(value, (str, Subject)) else value
    if not isinstance(items, Sequence) or isinstance(items, str) or not items:
        raise ValueError(f"SipNavEnv: subjects={value!r} must be a non-empty sequence of subject names or Subjects")
    out = []
    for s in items:
        if isinstance(s, Subject):
            out.append(s)
        elif isinstance(s, str):
            try:
                out.append(get_subject(s))
            except (KeyError, ValueError) as exc:
                raise ValueError(f"SipNavEnv: subjects contains {s!r}, which is not a known subject ({exc})") from None
        else:
            raise ValueError(f"SipNavEnv: subjects contains {s!r}, expected a subject name or a sipnav.sim.Subject")
    return tuple(out)


def _offset_range(value) -> tuple[float, float]:
    lo, hi = (value, value) if isinstance(value, (int, float)) and not isinstance(value, bool) else tuple(value) \
        if isinstance(value, Sequence) and len(value) == 2 else (None, None)
    ok = all(isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) and -1.0 <= v <= 1.0
             for v in (lo, hi)) and lo <= hi
    if not ok:
        raise ValueError(f"SipNavEnv: offset_frac={value!r} must be a fraction of the rib spacing in [-1, 1], "
                         "or a range (low, high) of them with low <= high")
    return float(lo), float(hi)


def _int_at_least(key: str, value, low: int) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < low:
        raise ValueError(f"SipNavEnv: {key}={value!r} must be an integer >= {low}")
    return int(value)


class SipNavEnv(gym.Env):
    """Navigate a robot-held ultrasound probe the last centimetre to the SIP of a simulated subject.

    One episode is one navigation of the paper's protocol (Sec. III-A/B): the probe
    starts at the SIP of a subject translated by ``offset_frac * d_rib`` along its own x
    axis (orientation kept, so no longer normal to the curved skin) and is pressed on
    the chest; the agent commands a probe twist each image period (33 ms) and the
    episode ends on reaching the SIP, on a supervisor abort, or at the time limit
    (150 steps, the paper's 5 s). Per episode, from ``self.np_random``: the subject (from
    ``subjects``), the offset (uniform in ``offset_frac``), the tissue seed (from
    ``tissue_seeds``), the breathing phase (uniform in [0, 2 pi)) and the image and sensor
    noise seed; ``reset(seed=s)`` reproduces an episode exactly, and the same actions
    give the same observations and rewards.

    **Observation** (``spaces.Dict``)

    ==================  ===========  =======  ==========================================================
    key                 shape        dtype    meaning [unit]
    ==================  ===========  =======  ==========================================================
    ``image``           (256, 256)   uint8    the latest B-mode frame (rows: depth, columns: probe x)
    ``lasers``          (4,)         float32  A-SEE distances S1..S4 [m] (S1 -y, S2 +x, S3 +y, S4 -x);
                                              a reading that is out of range (``inf``) or missing
                                              (NaN) reads the sensor's maximum range (1.2 m)
    ``lasers_valid``    (4,)         int8     1 where the reading is a valid distance, 0 where replaced
    ``force``           (1,)         float32  measured contact force along the probe axis [N] (sensor
                                              noise and drifting bias included; not the true force)
    ``features``        (2, 4)       float32  only with ``features=True``: rows PL, RS; columns the
                                              matched query point x, z and template point x*, z*
                                              [m, probe frame] of the anatomical feature map (Eq. 5),
                                              from ``perception`` on the same frame; zeros if missing
    ``features_valid``  (2,)         int8     only with ``features=True``: 1 where the class was matched
    ==================  ===========  =======  ==========================================================

    Timing: each step ends ``perception_latency_steps`` (10 ms) after an image capture,
    as sipnav's controller receives a frame's features; the observation holds that frame
    and the latest laser (50 Hz) and force (1 kHz) readings. ``reset`` runs those first
    10 ms (the supervisor establishing contact, no agent command), so the first
    observation holds the frame taken at ``t = 0``.

    **Action**: ``(6,)`` float32 probe twist ``[vx, vy, vz, wx, wy, wz]`` in the probe frame
    [m/s, rad/s], a ``Box`` of +-``min(FusionLimits, SupervisorLimits)`` speed (0.04 m/s,
    0.5 rad/s per component by default), clipped into it, then scaled into the speed
    envelope by norm (direction kept). It is held for the 33 base steps of the step; every
    base step the supervisor maps it to joint velocities through the controller's damped
    Jacobian pseudo-inverse and jerk limiter, with all its rules:

    ==========  ====================================================================
    component   executed while (else that component is zero)
    ==========  ====================================================================
    vx, wy      the supervisor is in ``servo``/``done`` and has a fresh, confirmed frame
                (in-plane motion; the first step's are not executed: a stream is used
                from its second frame on)
    wx          in ``servo``/``done`` and in image and anatomy holds, while the lasers
                are valid (A-SEE's axis)
    vz          in ``servo``/``done`` and in image, anatomy, workspace and joint-limit
                holds (the force loop's axis); never towards the body faster than
                5 mm/s below 2 N of contact
    vy, wz      never: no law owns them in sipnav (Eq. 10), the supervisor drops them
    all         never in ``approach`` (the supervisor moves along +z at 5 mm/s until
                2 N), in a force hold (it backs off) or in ``abort`` (it retreats)
    ==========  ====================================================================

    The force loop and A-SEE do **not** run unless the agent commands them: a zero action
    keeps the probe where it is, riding the breathing chest with whatever force results.
    The supervisor still acts on its own: approach along the probe axis while the force is
    below 0.5 N (contact lost), back off above 8 N, abort above 12 N, hold at the workspace
    bound (40 mm, 20 deg from the start pose), hold without fresh frames or anatomy (its
    anatomy watchdog reads the simulator's ground-truth instances, the one oracle here, never
    observed by the agent). A non-finite action aborts (no joint command from NaN).

    **Reward** per step, at the pose and true force after it::

        r = -(trans_per_mm * e_t[mm] + rot_per_deg * e_r[deg] + force_per_n * |F_true - 3.5 N|)
            + success_bonus                       on the step that reaches the SIP
            - abort_penalty - cost * steps_left   on the step the supervisor aborts

    ``e_t``, ``e_r``: translation and rotation error of the probe pose to the static
    reference (SIP) pose at ``t = 0``, in the base frame (the paper's definition).

    **Termination**: *reached* (``info["is_success"]``): within ``targets`` (2 mm and 2 deg of
    the static reference pose) at the end of ``settle_steps`` consecutive steps (3: 99 ms); or
    *aborted*: the supervisor entered ``abort`` (or the arm stopped on a reflex).
    **Truncation**: ``max_steps`` steps (150: 4.95 s of simulated time). ``info`` carries
    ``t_s``, ``trans_mm``, ``rot_deg`` (static reference), ``trans_mm_breathing``,
    ``rot_deg_breathing`` (the SIP moved with the chest), ``force_n``, ``true_force_n``,
    ``supervisor_state``, ``supervisor_reason``, ``reason`` (why the episode ended, or ""),
    ``is_success``, ``aborted``, ``twist_commanded``, ``twist_executed`` ((6,) [m/s, rad/s]),
    ``subject``, ``offset_mm``.

    Parameters
    ----------
    perception: ``"lusnet"`` or ``"oracle"``: the perception and template of ``resources``
        (made from it when ``resources`` is None; default ``"lusnet"``). The environment
        never runs it on its own, except for the ``features`` observation; it is there for the
        policies that run on this env (:class:`~sipnav.envs.SipNavPolicy`).
    subjects: subject names or :class:`~sipnav.sim.Subject` objects to draw from (default: the five humans).
    offset_frac: start offset along probe x as a fraction of the subject's rib spacing, or a
        range ``(low, high)`` to draw it from uniformly (default 0.5: the paper's d_rib/2).
    tissue_seeds: tissue (speckle) seeds to draw from (default ``(0,)``: the protocol's same
        tissue per subject; a new seed costs about 1.5 s to generate, four are cached).
    max_steps: time limit in steps.
    settle_steps: steps in a row within the targets that count as reaching the SIP.
    features: add the ``features`` observation (runs ``perception`` every step).
    render_mode: None or ``"rgb_array"``.
    render_overlay: draw the SIP's position and the pose error on the rendered frame.
    resources: shared perception, template and kinematics (:func:`sipnav.nav.make_resources`).
    control: the laws' freshness limits and the fusion limits (speed envelope, damping).
    limits: the supervisor's limits.
    timing: sensor periods; the image period is the step.
    reward: the reward's weights.
    targets: what counts as reaching the SIP.
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 30}

    def __init__(
        self,
        perception: str | None = None,
        subjects: Sequence[str | Subject] = HUMANS,
        offset_frac: float | tuple[float, float] = 0.5,
        tissue_seeds: Sequence[int] = (0,),
        max_steps: int = 150,
        settle_steps: int = 3,
        features: bool = False,
        render_mode: str | None = None,
        render_overlay: bool = True,
        resources: Resources | None = None,
        control: ControlSpec | None = None,
        limits: SupervisorLimits | None = None,
        timing: TimingSpec | None = None,
        reward: RewardWeights | None = None,
        targets: Targets = TARGETS,
    ) -> None:
        if perception is not None and perception not in PERCEPTION_KINDS:
            raise ValueError(f"SipNavEnv: perception={perception!r}, expected one of {PERCEPTION_KINDS}")
        if resources is not None and not isinstance(resources, Resources):
            raise ValueError(f"SipNavEnv: resources={resources!r} must be a sipnav.nav.Resources (make_resources)")
        if resources is not None and perception is not None and resources.perception.name != perception:
            raise ValueError(f"SipNavEnv: perception={perception!r} but resources hold the "
                             f"{resources.perception.name!r} perception")
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"SipNavEnv: render_mode={render_mode!r}, expected None or one of "
                             f"{self.metadata['render_modes']}")
        for key, value, kind in (("control", control, ControlSpec), ("limits", limits, SupervisorLimits),
                                 ("timing", timing, TimingSpec), ("reward", reward, RewardWeights),
                                 ("targets", targets, Targets)):
            if value is not None and not isinstance(value, kind):
                raise ValueError(f"SipNavEnv: {key}={value!r} must be a {kind.__name__}")
        for key, value in (("features", features), ("render_overlay", render_overlay)):
            if not isinstance(value, bool):
                raise ValueError(f"SipNavEnv: {key}={value!r} must be True or False")
        seeds = tuple(tissue_seeds) if isinstance(tissue_seeds, Sequence) else ()
        if not seeds:
            raise ValueError(f"SipNavEnv: tissue_seeds={tissue_seeds!r} must be a non-empty sequence of integers >= 0")
        self.tissue_seeds = tuple(_int_at_least("tissue_seeds", s, 0) for s in seeds)
        self.subjects = _subjects(subjects)
        self.offset_range = _offset_range(offset_frac)
        self.max_steps = _int_at_least("max_steps", max_steps, 1)
        self.settle_steps = _int_at_least("settle_steps", settle_steps, 1)
        self.control = control or ControlSpec()
        self.limits = limits or SupervisorLimits()
        self.timing = timing or TimingSpec()
        self.reward_weights = reward or RewardWeights()
        self.targets = targets
        self.features = features
        self.render_mode = render_mode
        self.render_overlay = render_overlay
        kind = perception or (resources.perception.name if resources is not None else "lusnet")
        self.resources = resources or make_resources(PerceptionSpec(kind), self.control.force.target_n)
        self._watch = _AnatomyWatch(self.resources.perception if getattr(self.resources.perception, "oracle", False)
                                    else OraclePerception())
        self.world_config = WorldConfig()
        cfg = self.world_config
        #: the image grid of the observed frames (pixel <-> probe-frame mm).
        self.geometry = cfg.geometry or ImageGeometry.for_probe(cfg.probe, cfg.image_width, cfg.image_height)
        self._period = self.timing.image_every_steps
        self._preroll = max(self.timing.perception_latency_steps, 1)
        #: duration of one step [s] (one image period).
        self.dt = self._period * CONTROL_DT_S

        lin = min(self.control.fusion.max_linear_m_s, self.limits.max_linear_m_s)
        ang = min(self.control.fusion.max_angular_rad_s, self.limits.max_angular_rad_s)
        high = np.array([lin, lin, lin, ang, ang, ang], dtype=np.float32)
        self.action_space = spaces.Box(-high, high, dtype=np.float32)
        obs = {
            "image": spaces.Box(0, 255, (cfg.image_height, cfg.image_width), dtype=np.uint8),
            "lasers": spaces.Box(0.0, np.float32(cfg.lasers.max_range_m), (4,), dtype=np.float32),
            "lasers_valid": spaces.MultiBinary(4),
            "force": spaces.Box(-FORCE_BOUND_N, FORCE_BOUND_N, (1,), dtype=np.float32),
        }
        if features:
            obs["features"] = spaces.Box(-FEATURE_BOUND_M, FEATURE_BOUND_M, (len(CLASSES), 4), dtype=np.float32)
            obs["features_valid"] = spaces.MultiBinary(len(CLASSES))
        self.observation_space = spaces.Dict(obs)

        #: the current episode as data (subject, seeds, start), None before the first reset.
        self.navigation_spec: NavigationSpec | None = None
        self._loop: ClosedLoop | None = None
        self._done = False

    # --- episode --------------------------------------------------------------------------
    def _draw_episode(self, options: dict | None) -> NavigationSpec:
        """The next episode's spec, drawn from ``self.np_random`` (always the same draws, then ``options``)."""
        rng = self.np_random
        subject = self.subjects[int(rng.integers(len(self.subjects)))]
        frac = float(rng.uniform(*self.offset_range))
        tissue = self.tissue_seeds[int(rng.integers(len(self.tissue_seeds)))]
        phase = float(rng.uniform(0.0, 2.0 * math.pi))
        noise = int(rng.integers(2**31))
        options = dict(options or {})
        unknown = set(options) - {"subject", "offset_frac", "start"}
        if unknown:
            raise ValueError(f"SipNavEnv.reset: unknown options {sorted(unknown)}, expected 'subject', "
                             "'offset_frac' or 'start'")
        if "subject" in options:
            subject = _subjects([options["subject"]])[0]
        start = StartPose(offset_x_mm=frac * subject.rib_spacing_mm)
        if "offset_frac" in options:
            lo, hi = _offset_range(options["offset_frac"])
            if lo != hi:
                raise ValueError(f"SipNavEnv.reset: options['offset_frac']={options['offset_frac']!r} must be one number")
            start = StartPose(offset_x_mm=lo * subject.rib_spacing_mm)
        if "start" in options:
            if not isinstance(options["start"], StartPose) or "offset_frac" in options:
                raise ValueError(f"SipNavEnv.reset: options['start']={options['start']!r} must be a "
                                 "sipnav.nav.StartPose (and not given with 'offset_frac')")
            start = options["start"]
        return NavigationSpec(
            world=WorldSpec(subject, seed=tissue, breathing_phase_rad=phase, noise_seed=noise),
            start=start,
            perception=PerceptionSpec(self.resources.perception.name),
            control=self.control, supervisor=self.limits, timing=self.timing,
        )

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        """Start an episode (see the class docstring). ``options`` override what is drawn: ``subject`` (a name),
        ``offset_frac`` (one number), or ``start`` (a :class:`~sipnav.nav.StartPose`: any start relative to the
        SIP, e.g. tilted). Returns ``(observation, info)``."""
        super().reset(seed=seed)
        spec = self.navigation_spec = self._draw_episode(options)
        res, tm = self.resources, spec.timing
        _, world = build_world(spec.world)
        self._world = world
        self._T_ref = world.sip_pose(spec.force_n, t=0.0)
        T_start = self._T_ref @ spec.start.T_sip_start()
        self._robot = SimulatedRobot(res.kin, res.kin.inverse_kinematics(T_start))
        self._ctl = TwistCommandController(res.kin, spec.control)
        self._sup = Supervisor(self._ctl, spec.supervisor)
        self._tap, self._readings = _FrameTap(world), _LatestReadings()
        self._watch.last = None
        self._loop = ClosedLoop(
            world, res.kin, self._robot, self._sup, features=self._watch, template=res.template,
            image_every=tm.image_every_steps, laser_every=tm.laser_every_steps,
            perception_latency_steps=tm.perception_latency_steps, record_every=tm.image_every_steps,
            image_source=self._tap, observers=[self._readings],
        )
        self._steps, self._settled, self._done = 0, 0, False
        self._commanded = np.zeros(6)
        reason = self._run(self._preroll)
        self._done = bool(reason)
        return self._observation(), self._info(reason, False)

    def _run(self, n: int) -> str:
        """Run ``n`` base steps with the commanded twist; ``""``, or why the arm stopped (latched)."""
        for _ in range(n):
            cmd = self._loop.step()
            if isinstance(cmd, StopCommand) and cmd.latched:
                return cmd.reason
            if self._robot.stopped:
                return f"arm stopped: {self._robot.stop_reason}"
        return ""

    def step(self, action: np.ndarray):
        """Hold ``action`` ((6,) probe twist [m/s, rad/s]) for one image period; returns
        ``(observation, reward, terminated, truncated, info)``."""
        if self._loop is None:
            raise RuntimeError("SipNavEnv.step: call reset() first")
        if self._done:
            raise RuntimeError("SipNavEnv.step: the episode has ended (terminated or truncated); call reset()")
        a = np.asarray(action, dtype=np.float64)
        if a.shape != self.action_space.shape:
            raise ValueError(f"SipNavEnv.step: action must have shape {self.action_space.shape} "
                             f"[vx, vy, vz, wx, wy, wz], got {a.shape}")
        a = np.clip(a, self.action_space.low, self.action_space.high)  # NaN stays NaN: the supervisor aborts
        self._commanded = a
        self._ctl.command_twist(a)
        stopped = self._run(self._period)
        self._steps += 1

        err = self._errors()
        w = self.reward_weights
        cost = w.step_cost(err["trans_mm"], err["rot_deg"], err["true_force_n"] - self.control.force.target_n)
        reward = -cost
        aborted = bool(stopped) or self._sup.state == State.ABORT
        reached = not aborted and self.targets.reached(err["trans_mm"], err["rot_deg"])
        self._settled = self._settled + 1 if reached else 0
        success = self._settled >= self.settle_steps
        reason = ""
        if aborted:
            reward -= w.abort_penalty + cost * (self.max_steps - self._steps)
            reason = stopped if stopped and self._sup.state != State.ABORT else self._sup.ended
        elif success:
            reward += w.success_bonus
            reason = (f"reached the SIP: within {self.targets.trans_mm} mm and {self.targets.rot_deg} deg "
                      f"for {self.settle_steps} steps")
        terminated = aborted or success
        truncated = not terminated and self._steps >= self.max_steps
        if truncated:
            reason = f"time limit: {self.max_steps} steps ({self.max_steps * self.dt:.2f} s)"
        self._done = terminated or truncated
        return self._observation(), float(reward), terminated, truncated, self._info(reason, success, err)

    # --- observation and info ---------------------------------------------------------------
    def _observation(self) -> dict:
        frame = self._tap.frame
        lasers = np.full(4, np.nan) if self._readings.lasers is None else np.asarray(self._readings.lasers.value, float)
        lm = self.world_config.lasers
        valid = np.isfinite(lasers) & (lasers >= lm.min_range_m) & (lasers <= lm.max_range_m)
        f = float(self._readings.force.value) if self._readings.force is not None else math.nan
        obs = {
            "image": frame.image.copy(),
            "lasers": np.where(valid, lasers, lm.max_range_m).astype(np.float32),
            "lasers_valid": valid.astype(np.int8),
            "force": np.array([np.clip(f, -FORCE_BOUND_N, FORCE_BOUND_N) if math.isfinite(f) else 0.0], np.float32),
        }
        if self.features:
            obs["features"], obs["features_valid"] = self._features(frame)
        return obs

    def _features(self, frame: Frame) -> tuple[np.ndarray, np.ndarray]:
        """The ``features`` observation of ``frame`` (``perception`` + the anatomical feature map)."""
        out, valid = np.zeros((len(CLASSES), 4), np.float32), np.zeros(len(CLASSES), np.int8)
        last = self._watch.last
        try:
            if last is not None and last[0] is frame and self._watch.oracle is self.resources.perception:
                result = last[1]  # the oracle already ran on this frame
            else:
                result = self.resources.perception(frame)
            feats = self.resources.template.features(result.centroids)
        except (ValueError, RuntimeError):  # a refused frame: no features, as in the loop
            return out, valid
        for i, name in enumerate(CLASSES):
            if name in feats:
                p, p_star = feats[name]
                out[i] = np.clip([p[0], p[2], p_star[0], p_star[2]], -FEATURE_BOUND_M, FEATURE_BOUND_M)
                valid[i] = 1
        return out, valid

    def _errors(self) -> dict:
        """Pose errors (static and breathing-moved SIP) and forces at the arm's current state."""
        t = self._robot.t
        T = self.resources.kin.probe_pose(self._robot.read_state().q)
        out = {}
        for key, T_ref in (("", self._T_ref), ("_breathing", self._world.sip_pose(self.control.force.target_n, t))):
            dp, dr = pose_error(T_ref, T)
            out[f"trans_mm{key}"] = float(np.linalg.norm(dp) * 1e3)
            out[f"rot_deg{key}"] = float(np.degrees(np.linalg.norm(dr)))
        out["true_force_n"] = float(self._world.true_force(T, t))
        out["T_base_probe"] = T
        return out

    def _info(self, reason: str, success: bool, err: dict | None = None) -> dict:
        err = err or self._errors()
        cmd = self._readings.cmd
        executed = cmd.twist_probe if isinstance(cmd, JointVelocityCommand) else np.zeros(6)
        f = self._readings.force
        spec = self.navigation_spec
        return {
            "t_s": float(self._robot.t),
            "steps": self._steps,
            "trans_mm": err["trans_mm"],
            "rot_deg": err["rot_deg"],
            "trans_mm_breathing": err["trans_mm_breathing"],
            "rot_deg_breathing": err["rot_deg_breathing"],
            "force_n": float(f.value) if f is not None else math.nan,
            "true_force_n": err["true_force_n"],
            "supervisor_state": self._sup.state.value,
            "supervisor_reason": self._sup.reason,
            "reason": reason,
            "is_success": bool(success),
            # the two success definitions of every sipnav table: at the static and at the breathing-moved SIP
            "success": bool(self.targets.reached(err["trans_mm"], err["rot_deg"])),
            "success_breathing": bool(self.targets.reached(err["trans_mm_breathing"], err["rot_deg_breathing"])),
            "aborted": self._sup.state == State.ABORT or bool(self._robot.stopped),
            "twist_commanded": np.array(self._commanded, dtype=float),
            "twist_executed": np.array(executed, dtype=float),
            "subject": spec.world.subject.name,
            "offset_mm": float(spec.start.offset_x_mm),
        }

    # --- render ----------------------------------------------------------------------------
    def render(self) -> np.ndarray | None:
        """``(H, W, 3)`` uint8: the latest frame, with the SIP's lateral position (green line) and the pose
        error, force and supervisor state written on it when ``render_overlay``. None without a render mode."""
        if self.render_mode is None:
            gym.logger.warn("SipNavEnv.render: no render_mode was given (use render_mode='rgb_array')")
            return None
        if self._loop is None:
            raise RuntimeError("SipNavEnv.render: call reset() first")
        rgb = np.repeat(self._tap.frame.image[:, :, None], 3, axis=2)
        if self.render_overlay:
            self._draw_overlay(rgb)
        return rgb

    def _draw_overlay(self, rgb: np.ndarray) -> None:
        import cv2

        T = self.resources.kin.probe_pose(self._robot.read_state().q)
        p = T[:3, :3].T @ (self._T_ref[:3, 3] - T[:3, 3]) * 1e3  # the SIP's origin in the probe frame [mm]
        g = self.geometry
        col, _ = g.mm_to_pixel(p[0], 0.0)
        col = int(np.clip(round(float(col)), 0, g.width - 1))
        cv2.line(rgb, (col, 0), (col, g.height - 1), (0, 200, 0), 1)
        err = self._errors()
        text = (f"{self._robot.t:.2f}s {err['trans_mm']:.1f}mm {err['rot_deg']:.1f}deg "
                f"{err['true_force_n']:.1f}N {self._sup.state.value}")
        cv2.putText(rgb, text, (3, 12), cv2.FONT_HERSHEY_SIMPLEX, 0.33, (255, 255, 0), 1, cv2.LINE_AA)
