"""Human demos v5 (docs/evaluation.md, "Bench v5"): a hand that enters from rest, human variation of the feasible
strategy, subtle infeasible strategies, and HaMeR-scale keypoint errors.

The v4 human (`pipeline.sim.episodes.human_path`, `pipeline.sim.sensors.detect_keypoints`) is untouched; a
generation config with `human_version=5` takes this path instead. Every draw comes from the generator passed in
(the demo's own stream, pipeline.sim.generate), so a demo is the same whatever else is generated.

- Rest and reach: the TCP starts 15-35 cm from the strategy's first contact point, on the far side of the scene
  from the robot or beside it, with a wrist orientation drawn from a resting distribution that does not depend
  on the strategy (the person faces the robot: the fingers point toward -x, pitched down, the palm semi-prone), and reaches the strategy's first waypoint (its grasp orientation) in at least 1 s
  (minimum-jerk position, slerp rotation: `motion.parametrize`).
- Feasible strategies: the task's `human_plan_v5(state, rng, "feasible")` (grasp offset along the part), then a
  wrist roll about the approach axis, an approach from a cone, a speed profile with bursts and pauses, tremor.
- Subtle infeasible strategies: "low_contact" and "wide_grasp" (the task's own plans), "over_twist" and "flick"
  (modifiers of the feasible plan, below).
- Hand scale: `hand_model.keypoints_world_scaled` with the demo's scale; `KeypointErrorV5` the detector's errors.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.spatial.transform import Rotation

from pipeline.sim import hand as hand_model
from pipeline.sim.motion import TimedPath, Waypoint, hand_tremor, parametrize, pose
from pipeline.sim.robot_model import HOME_Q
from pipeline.sim.scene import CONTROL_DT

HUMAN_VERSIONS = (4, 5)
SHOULDER = np.array([0.0, 0.0, 0.333])  # the Panda's joint 2 axis
REST_DISTANCE = (0.15, 0.35)  # m from the first contact point
REST_AZIMUTH_DEG = (-110.0, 110.0)  # about +x: the far side of the scene from the robot, and both sides
REST_ELEVATION_DEG = (15.0, 50.0)
REST_MIN_Z, REST_ABOVE_CONTACT = 0.12, 0.05
REST_MAX_FROM_SHOULDER, REST_MIN_FROM_HOME = 0.80, 0.15
REST_HEADING_SIGMA_DEG = 20.0  # the finger axis' heading about -x (the person faces the robot)
REST_PITCH_DEG = (10.0, 45.0)  # the fingers pitched down
REST_PRONATION_DEG = (-45.0, 20.0)  # palm normal turned from straight down about the finger axis
REST_JITTER_DEG = 8.0
REACH_MIN_SECONDS = 1.0
REACH_SPEED = (0.20, 0.30)  # m/s, mean speed of the reach
REACH_ANGULAR_SPEED = (0.8, 1.2)  # rad/s, mean turn rate of the reach (a wide reorientation takes longer)
HAND_SCALE = (0.85, 1.15)
ROLL_DEG = (10.0, 25.0)
ROLL_RESIDUAL = (0.3, 0.5)  # share of the roll kept from the contact on (the fingers align to the part)
CONE_DEG = 25.0
DEMO_SPEED = (0.75, 1.3)
SEGMENT_SPEED_LOG_SIGMA = 0.2
SEGMENT_SPEED_CLIP = (0.6, 1.5)
BURST_PROBABILITY, BURST_FACTOR, MAX_FACTOR = 0.2, (1.3, 1.6), 1.8
TURN_SEGMENT_DEG = 45.0  # a segment that turns the wrist more than this keeps at most the plan's pace
PAUSE_PROBABILITY, PAUSE_SECONDS = 0.25, (0.15, 0.6)
STROKE_TOL = 0.015  # a segment within this of the contact height at both ends is a push stroke
TWIST_EXTRA_DEG = (30.0, 75.0)  # past the Panda's joint-7 limit
TWIST_STEP_SECONDS = (0.4, 0.7)
FLICK_SPEED = (2.5, 4.0)  # m/s peak
FLICK_ANGULAR_SPEED = (12.0, 20.0)  # rad/s peak
FLICK_MIN_LENGTH, FLICK_THROW = 0.2, (0.25, 0.30)
FLICK_SETTLE_FACTOR = 0.3  # a flicked transport: the segments on to the release at this share of their time, no holds
MIN_JERK_PEAK = 1.875  # peak / mean speed of a minimum-jerk segment
STRATEGY_WEIGHTS = {"feasible": 0.45, "gross": 0.20, "subtle": 0.35}


@dataclass(frozen=True)
class V5Strategy:
    name: str
    intended_feasible: bool
    base: str  # "feasible", a task variant ("low_contact", "wide_grasp") or a v4 gross strategy's name
    modifier: str | None = None  # "over_twist" or "flick" on top of the feasible plan
    weight: float = 1.0
    hand_contacts: bool = True
    description: str = ""


DESCRIPTIONS = {
    "low_contact": "the feasible strategy with the contact a few cm too low: the fingers would go through the table",
    "wide_grasp": "spans the object wider than the Panda's 8 cm opening",
    "over_twist": "the feasible strategy with a wrist turn (and back) past the Panda's joint-7 range",
    "flick": "the feasible strategy with one fast flick beyond the arm's velocity limits",
}


def v5_strategies(task) -> tuple[V5Strategy, ...]:
    """The v5 strategy mix of a task (weights: feasible 0.45, the v4 gross ones 0.20, the subtle ones 0.35)."""
    if not task.v5_feasible:
        raise ValueError(f"task {task.name!r} has no v5 human strategies")
    feasible = task.strategy(task.v5_feasible)
    out = [V5Strategy(feasible.name, True, "feasible", None, STRATEGY_WEIGHTS["feasible"], feasible.hand_contacts,
                      f"{feasible.description}, as a person does it (offset, roll, cone, speed profile)")]
    for name in task.v5_gross:
        s = task.strategy(name)
        out.append(V5Strategy(name, False, name, None, STRATEGY_WEIGHTS["gross"] / len(task.v5_gross),
                              s.hand_contacts, s.description))
    subtle = [(v, v, None) for v in task.v5_variants] + [("over_twist", "feasible", "over_twist"),
                                                          ("flick", "feasible", "flick")]
    for name, base, modifier in subtle:
        contacts = feasible.hand_contacts and base != "wide_grasp"
        out.append(V5Strategy(name, False, base, modifier, STRATEGY_WEIGHTS["subtle"] / len(subtle), contacts,
                              DESCRIPTIONS[name]))
    return tuple(out)


def draw_strategy(task, rng: np.random.Generator) -> V5Strategy:
    strategies = v5_strategies(task)
    weights = np.array([s.weight for s in strategies])
    return strategies[rng.choice(len(strategies), p=weights / weights.sum())]


def draw_hand_scale(rng: np.random.Generator) -> float:
    return float(rng.uniform(*HAND_SCALE))


# --- geometry helpers --------------------------------------------------------------------------------

def _rz(angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _turned(wp: Waypoint, angle: float, **changes) -> Waypoint:
    """A copy of `wp` with its rotation turned by `angle` about its own approach axis z_E (TCP fixed)."""
    p = wp.pose.copy()
    p[:3, :3] = p[:3, :3] @ _rz(angle)
    kw = dict(pose=p, duration=wp.duration, gripper_closed=wp.gripper_closed, hold=wp.hold, attach=wp.attach,
              release=wp.release)
    kw.update(changes)
    return Waypoint(**kw)


def rotation_angle(a: np.ndarray, b: np.ndarray) -> float:
    """Geodesic angle (rad) between two rotation matrices."""
    return float(np.arccos(np.clip((np.trace(a.T @ b) - 1.0) / 2.0, -1.0, 1.0)))


def contact_index(waypoints: list[Waypoint]) -> int:
    """The first waypoint that attaches an object; for strategies that attach nothing (pushes), the second."""
    for i, wp in enumerate(waypoints):
        if wp.attach:
            return i
    return min(1, len(waypoints) - 1)


def _pre_contact_index(waypoints: list[Waypoint], ci: int) -> int | None:
    c = waypoints[ci].pose[:3, 3]
    for j in range(ci - 1, -1, -1):
        if np.linalg.norm(waypoints[j].pose[:3, 3] - c) > 0.02:
            return j
    return None


def home_tcp_position(world) -> np.ndarray:
    return world.kin.fk(HOME_Q)[:3, 3]


def rest_pose(contact: np.ndarray, rng: np.random.Generator, home_tcp: np.ndarray) -> tuple[np.ndarray, dict]:
    """(4x4 TCP pose at rest, its draws). Position: rejection sampling (docs/evaluation.md); orientation from
    strategy-independent draws only."""
    contact = np.asarray(contact, dtype=float)
    for _ in range(50):
        d = float(rng.uniform(*REST_DISTANCE))
        phi = np.radians(rng.uniform(*REST_AZIMUTH_DEG))
        theta = np.radians(rng.uniform(*REST_ELEVATION_DEG))
        u = np.array([np.cos(theta) * np.cos(phi), np.cos(theta) * np.sin(phi), np.sin(theta)])
        p = contact + d * u
        if (p[2] >= REST_MIN_Z and p[2] >= contact[2] + REST_ABOVE_CONTACT
                and np.linalg.norm(p - SHOULDER) <= REST_MAX_FROM_SHOULDER
                and np.linalg.norm(p - home_tcp) >= REST_MIN_FROM_HOME):
            break
    else:
        raise ValueError(f"no rest position for the contact point {contact.round(3).tolist()} in 50 draws")
    # The person faces the robot across the scene: the resting forearm, so the finger axis, points toward -x
    # (heading REST_HEADING_SIGMA_DEG around it), wherever the hand rests.
    heading = np.pi + np.radians(rng.normal(0.0, REST_HEADING_SIGMA_DEG))
    toward = np.array([np.cos(heading), np.sin(heading)])
    pitch = np.radians(rng.uniform(*REST_PITCH_DEG))
    z_l = np.array([np.cos(pitch) * toward[0], np.cos(pitch) * toward[1], -np.sin(pitch)])
    down = np.array([0.0, 0.0, -1.0])
    x_l = down - (down @ z_l) * z_l
    x_l /= np.linalg.norm(x_l)
    pronation = np.radians(rng.uniform(*REST_PRONATION_DEG))
    x_l = Rotation.from_rotvec(pronation * z_l).as_matrix() @ x_l
    y_l = np.cross(z_l, x_l)
    r_l = np.stack([x_l, y_l, z_l], axis=1)
    r_l = Rotation.from_rotvec(rng.normal(0.0, np.radians(REST_JITTER_DEG), 3)).as_matrix() @ r_l
    info = {"rest_distance_m": d, "rest_azimuth_deg": float(np.degrees(phi)),
            "rest_elevation_deg": float(np.degrees(theta)), "rest_heading_deg": float(np.degrees(heading))}
    return pose(p, r_l @ hand_model.HAND_TO_EE_ROTATION), info


# --- the human variation -------------------------------------------------------------------------------

def humanize(waypoints: list[Waypoint], ci: int, rng: np.random.Generator) -> tuple[list[Waypoint], dict]:
    """Wrist roll about the approach axis (all of it before the contact; from the first waypoint at the contact point
    on, a residual share of it: the fingers align to the part) and an approach from a cone (the pre-contact
    waypoint)."""
    roll = float(rng.choice([-1.0, 1.0]) * np.radians(rng.uniform(*ROLL_DEG)))
    residual = float(rng.uniform(*ROLL_RESIDUAL))
    azimuth = float(rng.uniform(0.0, 2 * np.pi))
    cone = float(np.radians(rng.uniform(0.0, CONE_DEG)))
    c = waypoints[ci].pose[:3, 3]
    at_contact = next(j for j, wp in enumerate(waypoints) if np.linalg.norm(wp.pose[:3, 3] - c) < 0.01)
    out = [_turned(wp, roll if j < at_contact else roll * residual) for j, wp in enumerate(waypoints)]
    pre = _pre_contact_index(out, ci)
    if pre is not None:
        c = out[ci].pose[:3, 3]
        axis = np.array([np.cos(azimuth), np.sin(azimuth), 0.0])
        out[pre].pose[:3, 3] = c + Rotation.from_rotvec(cone * axis).as_matrix() @ (out[pre].pose[:3, 3] - c)
    return out, {"roll_deg": float(np.degrees(roll)), "cone_deg": float(np.degrees(cone))}


def speed_profile(waypoints: list[Waypoint], ci: int, rng: np.random.Generator) -> dict:
    """Per-segment speeds around a demo speed, bursts and pauses (in place). Segment 0 is the reach (its own
    timing); the segment into the contact point and push strokes never burst; push strokes and wrist turns of
    more than 45 deg are never faster than the plan."""
    c = waypoints[ci].pose[:3, 3]
    demo_speed = float(rng.uniform(*DEMO_SPEED))
    bursts = pauses = 0
    for i, wp in enumerate(waypoints):
        factor = float(np.clip(demo_speed * np.exp(rng.normal(0.0, SEGMENT_SPEED_LOG_SIGMA)), *SEGMENT_SPEED_CLIP))
        burst = rng.random() < BURST_PROBABILITY
        burst_factor = float(rng.uniform(*BURST_FACTOR))
        pause = rng.random() < PAUSE_PROBABILITY
        pause_s = float(rng.uniform(*PAUSE_SECONDS))
        if pause:
            wp.hold += pause_s
            pauses += 1
        if i == 0:
            continue
        z0, z1 = waypoints[i - 1].pose[2, 3], wp.pose[2, 3]
        stroke = abs(z0 - c[2]) < STROKE_TOL and abs(z1 - c[2]) < STROKE_TOL
        into_contact = np.linalg.norm(wp.pose[:3, 3] - c) < 0.01
        if burst and not stroke and not into_contact:
            factor = min(MAX_FACTOR, factor * burst_factor)
            bursts += 1
        turn = rotation_angle(waypoints[i - 1].pose[:3, :3], wp.pose[:3, :3]) > np.radians(TURN_SEGMENT_DEG)
        if turn or stroke:  # the arm follows a wrist turn or a push stroke only at the plan's pace or slower
            factor = min(factor, 1.0)
        wp.duration = wp.duration / factor
    return {"demo_speed": demo_speed, "bursts": bursts, "pauses": pauses}


def over_twist(world, waypoints: list[Waypoint], ci: int, rng: np.random.Generator) -> tuple[list[Waypoint], dict]:
    """Turn about the approach axis and back, in the air (the lift after the grasp; for pushes the pre-contact
    waypoint), by the Panda's remaining joint-7 range at that pose (IK from home) plus 20-45 deg, toward the
    nearer limit."""
    at = ci + 1 if waypoints[ci].attach and ci + 1 < len(waypoints) else 0
    wp = waypoints[at]
    kin = world.kin
    q, _, _ = kin.ik(wp.pose, HOME_Q, iterations=100)
    q_turned, _, _ = kin.ik(_turned(wp, 0.2).pose, q, iterations=100)
    sign_up = 1.0 if q_turned[6] >= q[6] else -1.0  # the tool turn that raises joint 7
    up, down = kin.limits.upper[6] - q[6], q[6] - kin.limits.lower[6]
    extra = np.radians(rng.uniform(*TWIST_EXTRA_DEG))
    delta = float(sign_up * (up + extra) if up <= down else -sign_up * (down + extra))
    steps = [float(rng.uniform(*TWIST_STEP_SECONDS)) for _ in range(3)]
    turned = [_turned(wp, delta / 2, hold=0.0),
              _turned(wp, delta, duration=steps[0], hold=0.0, attach=None, release=None),
              _turned(wp, delta / 2, duration=steps[1], hold=0.0, attach=None, release=None),
              _turned(wp, 0.0, duration=steps[2], attach=None, release=None)]
    return [*waypoints[:at], *turned, *waypoints[at + 1:]], {"twist_deg": float(np.degrees(delta)),
                                                             "twist_at_waypoint": at}


def flick(waypoints: list[Waypoint], ci: int, rng: np.random.Generator) -> dict:
    """One free-space segment after the contact at a speed the arm cannot follow (in place): the largest turn if
    one exceeds 60 deg (the bottle's), else the longest move (thrown further if it is the last and short); a
    flicked transport is set down and let go at once (no holds, the segments on to the release at 0.3 of their
    time)."""
    c = waypoints[ci].pose[:3, 3]
    candidates = []
    for j in range(ci + 1, len(waypoints)):
        a, b = waypoints[j - 1].pose, waypoints[j].pose
        stroke = abs(a[2, 3] - c[2]) < STROKE_TOL and abs(b[2, 3] - c[2]) < STROKE_TOL
        if stroke or np.linalg.norm(b[:3, 3] - c) < 0.01:
            continue
        candidates.append((j, float(np.linalg.norm(b[:3, 3] - a[:3, 3])), rotation_angle(a[:3, :3], b[:3, :3])))
    if not candidates:
        raise ValueError("no free-space segment after the contact to flick")
    turn = max(candidates, key=lambda t: t[2])
    v_peak = float(rng.uniform(*FLICK_SPEED))
    w_peak = float(rng.uniform(*FLICK_ANGULAR_SPEED))
    throw = float(rng.uniform(*FLICK_THROW))
    if turn[2] > np.radians(60.0):
        j, _, angle = turn
        duration = MIN_JERK_PEAK * angle / w_peak
        info = {"flick": "turn", "flick_peak": w_peak}
    else:
        j, length, _ = max(candidates, key=lambda t: t[1])
        if length < FLICK_MIN_LENGTH and j == len(waypoints) - 1:
            a = waypoints[j - 1].pose[:3, 3]
            direction = (waypoints[j].pose[:3, 3] - a) / max(length, 1e-9)
            waypoints[j].pose[:3, 3] = a + throw * direction
            length = throw
        duration = MIN_JERK_PEAK * length / v_peak
        info = {"flick": "move", "flick_peak": v_peak}
        release = next((k for k in range(j, len(waypoints)) if waypoints[k].release), None)
        if release is not None:  # tossed into place: no holds, the release follows at once
            for k in range(j, release + 1):
                waypoints[k].hold = 0.0
                if k > j:
                    waypoints[k].duration = max(2 * CONTROL_DT, waypoints[k].duration * FLICK_SETTLE_FACTOR)
    waypoints[j].duration = max(2 * CONTROL_DT, duration)
    info["flick_waypoint"] = j
    return info


@dataclass
class HumanPathV5:
    path: TimedPath
    grasp_rotation: np.ndarray  # the strategy's first waypoint's rotation, reached at the end of the reach
    info: dict = field(default_factory=dict)


def human_path_v5(world, state: dict, strategy: V5Strategy, rng: np.random.Generator) -> HumanPathV5:
    """The v5 human's TCP path for a strategy (rest, reach, the strategy), and what was drawn for it."""
    task = world.task
    if strategy.base in task.v5_gross:
        waypoints = task.strategy(strategy.base).plan(task, state, rng)
    else:
        waypoints = task.human_plan_v5(state, rng, strategy.base)
    ci = contact_index(waypoints)
    info: dict = {"strategy": strategy.name, "base": strategy.base, "modifier": strategy.modifier}
    if strategy.base not in task.v5_gross:
        waypoints, extra = humanize(waypoints, ci, rng)
        info.update(extra)
    if strategy.modifier == "over_twist":
        waypoints, extra = over_twist(world, waypoints, ci, rng)
        info.update(extra)
    contact = waypoints[ci].pose[:3, 3].copy()
    start, extra = rest_pose(contact, rng, home_tcp_position(world))
    info.update(extra)
    turn = rotation_angle(start[:3, :3], waypoints[0].pose[:3, :3])
    reach = max(REACH_MIN_SECONDS, info["rest_distance_m"] / float(rng.uniform(*REACH_SPEED)),
                turn / float(rng.uniform(*REACH_ANGULAR_SPEED)))
    waypoints[0].duration = reach
    info.update(speed_profile(waypoints, ci, rng))
    if strategy.modifier == "flick":
        info.update(flick(waypoints, ci, rng))
    path = parametrize(start, False, waypoints, CONTROL_DT)
    path.poses[:, :3, 3] += hand_tremor(len(path.times), rng)
    path.reach_steps = int(round(reach / CONTROL_DT))
    if strategy.base == "wide_grasp":
        path.pinch_aperture = float(task.v5_wide_aperture)
        path.open_aperture = float(task.v5_wide_aperture) + 0.02
    info["reach_seconds"] = float(reach)
    info["contact_point"] = contact.tolist()
    return HumanPathV5(path, waypoints[0].pose[:3, :3].copy(), info)


# --- keypoint errors at HaMeR's scale ------------------------------------------------------------------

@dataclass(frozen=True)
class KeypointNoiseV5:
    rms_px: tuple[float, float] = (3.5, 5.5)  # per demo: 2D RMS of a visible joint's error (bias + AR), no outliers
    bias_share: float = 0.3  # of the variance
    rho: float = 0.9  # AR(1) coefficient per frame
    outlier_rate: tuple[float, float] = (0.01, 0.02)  # per demo: share of camera frames
    finger_outlier_share: float = 0.7  # else the whole hand
    finger_shift_px: tuple[float, float] = (15.0, 40.0)
    hand_shift_px: tuple[float, float] = (20.0, 60.0)


FINGERS = ((1, 2, 3, 4), (5, 6, 7, 8), (9, 10, 11, 12), (13, 14, 15, 16), (17, 18, 19, 20))


class KeypointErrorV5:
    """One camera's detector error over a demo: per-joint bias + AR(1) + outlier frames. `step()` once per frame
    (dropped frames too), in frame order."""

    def __init__(self, rng: np.random.Generator, noise: KeypointNoiseV5 = KeypointNoiseV5(),
                 joints: int = hand_model.NUM_JOINTS) -> None:
        self.rng, self.noise = rng, noise
        self.rms = float(rng.uniform(*noise.rms_px))
        per_axis = self.rms / np.sqrt(2.0)
        self.bias_sigma = per_axis * np.sqrt(noise.bias_share)
        self.ar_sigma = per_axis * np.sqrt(1.0 - noise.bias_share)
        self.bias = rng.normal(0.0, self.bias_sigma, (joints, 2))
        self.outlier_rate = float(rng.uniform(*noise.outlier_rate))
        self.state = rng.normal(0.0, self.ar_sigma, (joints, 2))  # stationary start
        self.frames = 0

    def step(self) -> tuple[np.ndarray, bool]:
        """(error in px (J, 2) for this frame, whether the frame is an outlier)."""
        n, rng = self.noise, self.rng
        if self.frames:
            self.state = n.rho * self.state + np.sqrt(1.0 - n.rho**2) * rng.normal(0.0, self.ar_sigma, self.state.shape)
        self.frames += 1
        err = self.bias + self.state
        outlier = rng.random() < self.outlier_rate
        finger = rng.random() < n.finger_outlier_share
        which = int(rng.integers(len(FINGERS)))
        angle = rng.uniform(0.0, 2 * np.pi)
        size = rng.uniform(*(n.finger_shift_px if finger else n.hand_shift_px))
        if outlier:
            shift = size * np.array([np.cos(angle), np.sin(angle)])
            err = err.copy()
            if finger:
                err[list(FINGERS[which])] += shift
            else:
                err += shift
        return err, bool(outlier)
