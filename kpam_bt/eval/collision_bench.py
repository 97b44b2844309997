"""`kpam-bt bench collision [--count N] [--seed S] [--json]`: the torque collision detector, measured.

Motions are planned and executed in the cell through the robot interface (`SimRobot`,
`TrajectoryExecution`, `Gripper`) with the shipped `CollisionConfig`; the simulator's contact
points are read only to label each motion (this bench, like the judges, may read truth). Per
test mug (`count` of them, test split from index `seed`), in a cell with the shelf:

- **normal motions, nothing held**: free joint motions (0.6 of the speed limits) between random
  tool poses above the table and straight tool lines of 5 to 20 cm (0.25 and 0.5);
- **a pick**: pregrasp, the approach line (contact expected from 0.4 of it), closing, the lift
  line (contact expected all along: the mug leaves the table);
- **normal motions holding the mug**, as above (load identified at each motion's start);
- **place and retreat**: the mug lowered onto the table to 0 to 2 cm past touching (contact
  expected from 0.5 of the line), opened, and the hand backed off 10 cm (contact expected over its
  first 0.3);
- **held bumps**: the held mug driven, with no contact expected, down into the table and sideways
  into a static box (a fixture the plan does not know of), then backed off 5 cm up (contact
  expected all along: it starts pressing, and the load identified then is wrong) and let settle;
- **bumps**: in a cell without the mug, a static 6 cm box put across a free motion (where the hand,
  the wrist or the forearm passes at a random 30-80 % of it) or a line.

A motion is a false alarm when the detector fails it while the simulator shows no contact outside
the expected window (and none at all of the robot with what it must not touch). Bumps report the
detection rate, the time and the distance the touching link travelled from first contact to
detection, the force at detection and the peak contact force (over the motion and 0.2 s after it
stopped). The smallest push the thresholds catch at the tool, the wrist and the elbow is computed
from the Jacobians over random poses and directions. The residual
of the estimator in free motion (nothing touching) is reported per joint, median and max. Holding
motions also report what subtracting the estimate at the start (``start_bias``) would have seen.
With --json the last line is the whole report.
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import numpy as np
import pybullet as p
import trimesh
from scipy.spatial.transform import Rotation

from kpam_bt import registry
from kpam_bt.errors import UserInputError
from kpam_bt.motion.cartesian import CartesianPathError, plan_cartesian_line
from kpam_bt.motion.collision_detector import CollisionConfig, CollisionDetector
from kpam_bt.motion.execution import ExecutionConfig, ExecutionState, TrajectoryExecution
from kpam_bt.motion.grasp import plan_grasps
from kpam_bt.motion.gripper import Gripper
from kpam_bt.motion.ik import solve_ik
from kpam_bt.motion.kinematics import TOOL_FRAME, panda_model
from kpam_bt.motion.trajectory import JointTrajectory, panda_speed_limits, trajectory_along_path, trajectory_through_waypoints
from kpam_bt.transforms import rot_z, transform_points
from kpam_bt.world.cell import Cell
from kpam_bt.world.objects.asset import load_asset
from kpam_bt.world.robot import HOME_Q
from kpam_bt.world.sim_robot import SimRobot

DEFAULT_COUNT = 4
MOTIONS_PER_KIND = 6  # free motions, lines, holding free motions, holding lines, bumps: per test mug
HELD_BUMPS = 2  # of each kind (table, box) per test mug
FREE_SPEED, LINE_SPEEDS, RETREAT_SPEED = 0.6, (0.25, 0.5), 0.5  # the Toolbox's speed fractions
CONTACT_EXECUTION = ExecutionConfig(goal_tolerance_rad=0.01, goal_velocity_tolerance_rad_s=0.05)  # lines ending in contact
PLACE_OVERSHOOT_M = 0.02  # a place line ends up to this far past touching (the place pose's perception error)
TRUTH_FORCE_N = 0.5  # a contact pushing less than this does not count
AFTER_STOP_S = 0.2
BUMP_LINKS = {"hand": 8, "wrist": 6, "forearm": 4}  # where a bump box is put: on the path of this link
SOFT_STIFFNESS_N_M, SOFT_DAMPING_N_S_M = 3000.0, 20.0  # a compliant bump: 20 N about 7 mm in
LIMITS = panda_speed_limits()


@dataclass
class Run:
    """One executed motion, as the detector saw it and as the simulator labels it."""

    kind: str
    state: str
    reason: str | None
    detected: bool  # failed by the torque detector
    contact: bool  # the simulator shows contact outside the expected window
    peak_ratio: float
    peak_contact_ratio: float
    peak_ratio_start_bias: float | None = None  # holding only: what subtracting the start estimate would have seen
    peak_Nm: dict[str, list[float]] = field(default_factory=dict)  # per load compensation, per joint, max |tau| outside expected contact
    peak_contact_Nm: list[float] | None = None  # per joint, max |tau| in the expected-contact window
    first_contact_s: float | None = None
    detect_s: float | None = None
    travel_mm: float | None = None  # of the touching link, from first contact to detection
    peak_force_N: float = 0.0
    force_at_detection_N: float | None = None
    residual_Nm: list[list[float]] = field(default_factory=list, repr=False)  # |tau_ext| per step, contact-free motions

    @property
    def false_alarm(self) -> bool:
        return self.detected and not self.contact


def _random_tool_pose(rng: np.random.Generator, z_range: tuple[float, float]) -> np.ndarray:
    """A tool pose over the table: pointing down as at HOME_Q, turned up to 90 degrees, tilted up to 20."""
    X = np.eye(4)
    tilt = Rotation.from_rotvec([*rng.uniform(-0.35, 0.35, 2), 0.0]).as_matrix()
    X[:3, :3] = rot_z(rng.uniform(-np.pi / 2, np.pi / 2)) @ tilt @ panda_model().fk(np.array(HOME_Q), TOOL_FRAME)[:3, :3]
    X[:3, 3] = [rng.uniform(0.3, 0.65), rng.uniform(-0.3, 0.3), rng.uniform(*z_range)]
    return X


class _Bench:
    def __init__(self, cell: Cell, rng: np.random.Generator):
        self.cell, self.rng = cell, rng
        self.robot = SimRobot(cell)
        self.gripper = Gripper(self.robot)
        self.panda = panda_model()
        self.held: int | None = None  # the held body (truth, for labels)
        self.runs: list[Run] = []

    # Truth, for labels only
    def _contacts(self, obstacle: int | None) -> list[tuple]:
        """Contacts pushing over TRUTH_FORCE_N that the motion must not make: (robot link or -2 for
        the held object, normal force); with `obstacle`, only those with it."""
        client, robot = self.cell.client, self.cell.robot.body
        found = []
        for c in p.getContactPoints(bodyA=robot, physicsClientId=client):
            if c[9] < TRUTH_FORCE_N or c[2] == self.held:
                continue
            if obstacle is None or c[2] == obstacle:
                found.append((c[3], c[9]))
        if self.held is not None:
            for c in p.getContactPoints(bodyA=self.held, physicsClientId=client):
                if c[2] != robot and c[9] >= TRUTH_FORCE_N and (obstacle is None or c[2] == obstacle):
                    found.append((-2, c[9]))
        return found

    def _point(self, link: int) -> np.ndarray:
        if link == -2:
            return np.array(p.getBasePositionAndOrientation(self.held, physicsClientId=self.cell.client)[0])
        return np.array(p.getLinkState(self.cell.robot.body, link, computeForwardKinematics=True, physicsClientId=self.cell.client)[4])

    def execute(
        self,
        kind: str,
        trajectory: JointTrajectory,
        *,
        expected: tuple[float, float] | None = None,
        obstacle: int | None = None,
        config: ExecutionConfig = ExecutionConfig(),
    ) -> Run:
        robot, holding = self.robot, self.held is not None
        execution = TrajectoryExecution(robot, trajectory, config, expected_contact=expected, holding=holding)
        shadows = {
            method: CollisionDetector(
                self.panda,
                replace(config.collision, load_compensation=method),
                robot.control_period_s,
                holding=holding,
                q_start=robot.joint_positions(),
                tau_ext_start=robot.external_torques(),
            )
            for method in (("point_mass", "start_bias") if holding else ("point_mass",))
        }
        first: tuple[float, int, np.ndarray] | None = None
        residual, forces, status = [], [], execution.status
        while status.state is ExecutionState.RUNNING:
            status = execution.advance(1)
            t, tau = status.sim_time_s, robot.external_torques()
            expected_now = execution.contact_expected(t)
            for shadow in shadows.values():
                shadow.update(t, robot.joint_positions(), robot.joint_velocities(), tau, expected_now)
            contacts = self._contacts(obstacle)
            forces.append(sum(f for _, f in contacts))
            if contacts and first is None and not expected_now:
                link = max(contacts, key=lambda c: c[1])[0]
                first = (t, link, self._point(link))
            residual.append(np.abs(tau).tolist())
        peak_force = max(forces, default=0.0)
        if status.state is ExecutionState.FAILED:
            for _ in range(int(round(AFTER_STOP_S / robot.control_period_s))):
                robot.step()
                peak_force = max(peak_force, sum(f for _, f in self._contacts(obstacle)))
        detected = status.collision is not None
        run = Run(
            kind,
            status.state.value,
            status.reason,
            detected,
            first is not None,
            status.peak_torque_ratio,
            status.peak_contact_ratio,
            shadows["start_bias"].peak_ratio if holding else None,
            {method: shadow.peak_Nm.tolist() for method, shadow in shadows.items()},
            shadows["point_mass"].peak_contact_Nm.tolist() if expected is not None else None,
            peak_force_N=peak_force,
            force_at_detection_N=forces[-1] if detected else None,
            residual_Nm=residual if first is None and not holding and expected is None else [],
        )
        if first is not None:
            run.first_contact_s = first[0]
            if detected:
                run.detect_s = status.collision.time_s
                run.travel_mm = 1000 * float(np.linalg.norm(self._point(first[1]) - first[2]))
        self.runs.append(run)
        return run

    # Motions
    def random_pose(self, z_range: tuple[float, float]) -> np.ndarray:
        return _random_tool_pose(self.rng, z_range)

    def free_to(self, X_WT: np.ndarray, speed: float = FREE_SPEED) -> JointTrajectory | None:
        q = self.robot.joint_positions()
        result = solve_ik(X_WT, frame=TOOL_FRAME, q_seed=q)
        return trajectory_through_waypoints([q, result.q], LIMITS, speed) if result.success else None

    def line_to(self, X_WT: np.ndarray, speed: float) -> JointTrajectory | None:
        q = self.robot.joint_positions()
        try:
            path = plan_cartesian_line(self.panda.fk(q, TOOL_FRAME), X_WT, q, TOOL_FRAME)
        except CartesianPathError:
            return None
        return trajectory_along_path(path.q, LIMITS, speed)

    def tool_pose(self) -> np.ndarray:
        return self.panda.fk(self.robot.joint_positions(), TOOL_FRAME)

    def random_line(self, z_min: float) -> tuple[JointTrajectory | None, float]:
        X = self.tool_pose()
        direction = self.rng.normal(size=3)
        X[:3, 3] += self.rng.uniform(0.05, 0.2) * direction / np.linalg.norm(direction)
        X[2, 3] = max(X[2, 3], z_min)
        speed = float(self.rng.choice(LINE_SPEEDS))
        return self.line_to(X, speed), speed

    def normal_motions(self, prefix: str, z_range: tuple[float, float]) -> None:
        for _ in range(MOTIONS_PER_KIND):
            trajectory = self.free_to(self.random_pose(z_range))
            if trajectory is not None:
                self.execute(f"{prefix}free", trajectory)
                self.hold_still()
            trajectory, _ = self.random_line(z_range[0])
            if trajectory is not None:
                self.execute(f"{prefix}line", trajectory)
                self.hold_still()
            if self.held is not None and not self.gripper.grasp_check().held:
                return

    def hold_still(self, duration_s: float = 0.1) -> None:
        """Hold where the arm is for duration_s (a motion that failed leaves it braking, a bumped mug swinging)."""
        self.robot.command_joints(self.robot.joint_positions())
        for _ in range(int(round(duration_s / self.robot.control_period_s))):
            self.robot.step()

    def run_gripper(self) -> None:
        while self.gripper.advance(24).state is ExecutionState.RUNNING:
            pass

    def pick(self) -> bool:
        """Grasp the cell's mug (grasps planned on its true surface) and lift it 10 cm; True if held."""
        cell = self.cell
        mesh = trimesh.load(cell.asset.visual_path, force="mesh")
        cloud = transform_points(cell.X_WO(), mesh.sample(3000, seed=0))
        keypoints_W = {name: transform_points(cell.X_WO(), point) for name, point in cell.asset.keypoints_O.items()}
        q = self.robot.joint_positions()
        grasps = plan_grasps("mug", cloud, keypoints_W, reachable=lambda X: solve_ik(X, frame=TOOL_FRAME, q_seed=q).success)
        if not grasps:
            return False
        grasp = grasps[0]
        self.gripper.open(grasp.opening_m)
        self.run_gripper()
        for kind, trajectory, expected, config in (
            ("pregrasp", lambda: self.free_to(grasp.X_WGpregrasp), None, ExecutionConfig()),
            ("approach", lambda: self.line_to(grasp.X_WG, LINE_SPEEDS[0]), (0.4, 1.0), CONTACT_EXECUTION),
        ):
            planned = trajectory()
            if planned is None or self.execute(kind, planned, expected=expected, config=config).state != "done":
                return False
        self.gripper.close(40.0)
        self.run_gripper()
        self.held = cell.bodies["object"]
        X_up = self.tool_pose()
        X_up[2, 3] += 0.10
        lift = self.line_to(X_up, LINE_SPEEDS[0])
        if lift is None or self.execute("lift", lift, expected=(0.0, 1.0)).state != "done" or not self.gripper.grasp_check().held:
            self.held = None
            return False
        return True

    def lowest_held_point(self) -> float:
        return float(p.getAABB(self.held, physicsClientId=self.cell.client)[0][2])

    def held_bumps(self) -> None:
        for i in range(2 * HELD_BUMPS):
            X = self.tool_pose()
            X[:3, 3] = [self.rng.uniform(0.4, 0.6), self.rng.uniform(-0.15, 0.2), X[2, 3]]
            trajectory = self.free_to(X)
            if trajectory is None or self.execute("holding-free", trajectory).state != "done":
                return
            X = self.tool_pose()
            box = None
            if i % 2 == 0:
                X[2, 3] -= self.lowest_held_point() + 0.03
                kind = "held-into-table"
            else:
                aabb = np.array(p.getAABB(self.held, physicsClientId=self.cell.client))
                heading = rot_z(self.rng.uniform(-np.pi, np.pi))[:3, 0]
                centre = aabb.mean(axis=0) + (0.5 * np.linalg.norm(aabb[1, :2] - aabb[0, :2]) + 0.05) * heading
                shape = p.createCollisionShape(p.GEOM_BOX, halfExtents=[0.03, 0.03, 0.03], physicsClientId=self.cell.client)
                box = p.createMultiBody(0.0, shape, basePosition=centre.tolist(), physicsClientId=self.cell.client)
                X[:3, 3] += 0.15 * heading
                kind = "held-into-box"
            trajectory = self.line_to(X, LINE_SPEEDS[0])
            if trajectory is not None:
                self.execute(kind, trajectory, obstacle=box if box is not None else self.cell.bodies["table"])
            self.hold_still()
            if box is not None:
                p.removeBody(box, physicsClientId=self.cell.client)
                self.hold_still(0.5)  # the arm, pressed against the box, springs back when it goes
            X = self.tool_pose()
            X[2, 3] += max(0.05, 0.05 - self.lowest_held_point())  # the mug clear of the table again (it may have slipped)
            back = self.line_to(X, LINE_SPEEDS[0])
            if back is None or not self.gripper.grasp_check().held:
                return  # the next motion would start pressed against what was hit
            self.execute("held-back-off", back, expected=(0.0, 1.0))
            self.hold_still(0.5)

    def place_and_retreat(self) -> None:
        X = self.tool_pose()
        X[:3, 3] = [0.45, 0.2, X[2, 3]]
        trajectory = self.free_to(X)
        if trajectory is None or self.execute("holding-free", trajectory).state != "done":
            return
        X = self.tool_pose()
        X[2, 3] -= self.lowest_held_point() + self.rng.uniform(0.0, PLACE_OVERSHOOT_M)
        trajectory = self.line_to(X, LINE_SPEEDS[0])
        if trajectory is None:
            return
        self.execute("place", trajectory, expected=(0.5, 1.0), config=CONTACT_EXECUTION)
        self.robot.command_joints(self.robot.joint_positions())
        self.gripper.open(min(self.gripper.width_m() + 0.04, 0.08), 70.0)
        self.run_gripper()
        for _ in range(int(round(0.6 / self.robot.control_period_s))):
            self.robot.step()
        self.held = None
        X = self.tool_pose()
        X[:3, 3] -= 0.10 * X[:3, 2]
        trajectory = self.line_to(X, RETREAT_SPEED)
        if trajectory is not None:
            self.execute("retreat", trajectory, expected=(0.0, 0.3))

    def bumps(self) -> None:
        """MOTIONS_PER_KIND motions into a box each (a third of them lines), from random start poses."""
        client, robot = self.cell.client, self.cell.robot.body
        done, attempts, free_bumps = 0, 0, 0
        while done < MOTIONS_PER_KIND and attempts < 10 * MOTIONS_PER_KIND:
            attempts += 1
            start = solve_ik(self.random_pose((0.15, 0.5)), frame=TOOL_FRAME, q_seed=np.array(HOME_Q))
            if not start.success:
                continue
            self.cell.robot.set_q(start.q)
            self.hold_still()
            line = done % 3 == 2
            trajectory = self.random_line(0.12)[0] if line else self.free_to(self.random_pose((0.15, 0.5)))
            if trajectory is None:
                continue
            name = "hand" if line else list(BUMP_LINKS)[free_bumps % len(BUMP_LINKS)]
            self.cell.robot.set_q(trajectory.sample(self.rng.uniform(0.3, 0.8) * trajectory.duration_s)[0])
            centre = np.array(p.getLinkState(robot, BUMP_LINKS[name], computeForwardKinematics=True, physicsClientId=client)[0])
            self.cell.robot.set_q(trajectory.q_start)
            self.hold_still()
            if centre[2] < 0.04:
                continue
            shape = p.createCollisionShape(p.GEOM_BOX, halfExtents=[0.03, 0.03, 0.03], physicsClientId=client)
            box = p.createMultiBody(0.0, shape, basePosition=centre.tolist(), physicsClientId=client)
            soft = (done // 3) % 2 == 1
            if soft:
                p.changeDynamics(box, -1, contactStiffness=SOFT_STIFFNESS_N_M, contactDamping=SOFT_DAMPING_N_S_M, physicsClientId=client)
            if not p.getClosestPoints(robot, box, 0.02, physicsClientId=client):
                self.execute(f"bump-{'soft' if soft else 'rigid'}-{'line' if line else 'free'}", trajectory, obstacle=box)
                done += 1
                free_bumps += not line
            p.removeBody(box, physicsClientId=client)


def _sensitivity(rng: np.random.Generator, configurations: int = 300, directions: int = 50) -> dict:
    """The smallest push [N] the thresholds catch, at the tool, the wrist (panda_link6's origin) and
    the elbow (panda_link4's): over random tool poses above the table (IK from HOME_Q) and push
    directions, the force whose torques J^T F first reach a threshold. Median, 90th percentile."""
    panda, thresholds = panda_model(), np.asarray(CollisionConfig().thresholds_Nm)
    units = rng.normal(size=(directions, 3))
    units /= np.linalg.norm(units, axis=1)[:, None]
    forces: dict[str, list[np.ndarray]] = {"tool": [], "wrist": [], "elbow": []}
    frames = {"tool": TOOL_FRAME, "wrist": "panda_link6", "elbow": "panda_link4"}
    while len(forces["tool"]) < configurations:
        ik = solve_ik(_random_tool_pose(rng, (0.15, 0.5)), frame=TOOL_FRAME, q_seed=np.array(HOME_Q))
        if not ik.success:
            continue
        for name, frame in frames.items():
            J_v = panda.frame_jacobian(ik.q, frame, world_aligned=True)[:3]
            forces[name].append(1.0 / np.max(np.abs(units @ J_v) / thresholds, axis=1))
    return {name: {"median_N": float(np.median(f)), "p90_N": float(np.percentile(f, 90))} for name, f in forces.items()}


def _per_mug(asset, seed: int, with_object: bool) -> list[Run]:
    rng = np.random.default_rng(seed)
    with Cell.build(fixtures=("shelf",), noise_seed=seed) as cell:
        if with_object:
            cell.drop_object(asset, rng)
        bench = _Bench(cell, rng)
        if not with_object:
            bench.bumps()
            return bench.runs
        bench.normal_motions("", (0.2, 0.5))
        if bench.pick():
            bench.normal_motions("holding-", (0.3, 0.5))
            if bench.gripper.grasp_check().held:
                bench.held_bumps()
            if bench.gripper.grasp_check().held:
                bench.place_and_retreat()
        return bench.runs


def _summary(runs: list[Run]) -> dict:
    kinds: dict[str, list[Run]] = {}
    for run in runs:
        kinds.setdefault(run.kind, []).append(run)
    rows = {}
    for kind, group in kinds.items():
        contact = [r for r in group if r.contact]
        detected = [r for r in contact if r.detected]
        row = {
            "motions": len(group),
            "contact": len(contact),
            "detected": len(detected),
            "false_alarms": sum(r.false_alarm for r in group),
            "max_ratio_free": max((r.peak_ratio for r in group if not r.contact), default=None),
            "max_contact_ratio": max((r.peak_contact_ratio for r in group), default=None),
        }
        bias = [r.peak_ratio_start_bias for r in group if r.peak_ratio_start_bias is not None and not r.contact]
        if bias:
            row["max_ratio_free_start_bias"] = max(bias)
            row["start_bias_false_alarms"] = sum(b > 1.0 for b in bias)
        for method in ("point_mass", "start_bias"):
            peaks = [r.peak_Nm[method] for r in group if method in r.peak_Nm and not r.contact]
            if peaks:
                row[f"peak_Nm_free_{method}"] = np.max(peaks, axis=0).tolist()
        in_window = [r.peak_contact_Nm for r in group if r.peak_contact_Nm is not None]
        if in_window:
            row["peak_Nm_expected_contact"] = np.max(in_window, axis=0).tolist()
        if detected:
            row["force_at_detection_N_median"] = float(np.median([r.force_at_detection_N for r in detected]))
            row["force_at_detection_N_max"] = max(r.force_at_detection_N for r in detected)
            row["detect_ms_median"] = 1000 * float(np.median([r.detect_s - r.first_contact_s for r in detected]))
            row["detect_ms_max"] = 1000 * max(r.detect_s - r.first_contact_s for r in detected)
            row["travel_mm_median"] = float(np.median([r.travel_mm for r in detected]))
            row["travel_mm_max"] = max(r.travel_mm for r in detected)
        if contact:
            row["peak_force_N_median"] = float(np.median([r.peak_force_N for r in contact]))
            row["peak_force_N_max"] = max(r.peak_force_N for r in contact)
            row["missed"] = [r.reason for r in contact if not r.detected]
        rows[kind] = row
    residual = np.array([step for run in runs for step in run.residual_Nm])
    return {
        "kinds": rows,
        "residual_free_motion_Nm": {
            "steps": len(residual),
            "median": np.median(residual, axis=0).tolist() if len(residual) else None,
            "max": residual.max(axis=0).tolist() if len(residual) else None,
        },
    }


def main(args: argparse.Namespace) -> int:
    count = DEFAULT_COUNT if args.count is None else args.count
    if count < 1:
        raise UserInputError(f"--count {count}: must be at least 1")
    seed = getattr(args, "seed", 0) or 0
    start_s = time.perf_counter()
    runs: list[Run] = []
    with tempfile.TemporaryDirectory(prefix="kpam_bt_bench_") as scratch:
        for index in range(seed, seed + count):
            asset = load_asset(registry.load("category", "mug").generate("test", index, Path(scratch)))
            runs += _per_mug(asset, index, with_object=True)
            runs += _per_mug(asset, index, with_object=False)
    report = _summary(runs)
    report["force_to_detect"] = _sensitivity(np.random.default_rng(seed))
    report.update(count=count, seed=seed, config=asdict(CollisionConfig()), wall_s=time.perf_counter() - start_s)
    _print_table(report)
    if args.json:
        print(json.dumps(report))
    return 0


def _fmt(value, digits: int = 2) -> str:
    if value is None:
        return "-"
    return f"{value:.{digits}f}" if isinstance(value, float) else str(value)


def _print_table(report: dict) -> None:
    config = report["config"]
    print(f"collision detector: thresholds {config['thresholds_Nm']} N m (none in expected contact), "
          f"load {config['load_compensation']}; {report['count']} test mugs from {report['seed']}")
    header = ("kind", "motions", "contact", "detected", "false", "ratio_free", "ratio_bias", "ratio_contact", "detect_ms", "travel_mm", "F_detect_N", "F_peak_N")
    print(" ".join(f"{h:>13}" for h in header))
    for kind, row in report["kinds"].items():
        cells = (
            kind,
            row["motions"],
            row["contact"],
            row["detected"],
            row["false_alarms"],
            _fmt(row["max_ratio_free"]),
            _fmt(row.get("max_ratio_free_start_bias")),
            _fmt(row["max_contact_ratio"]),
            f"{_fmt(row.get('detect_ms_median'), 0)}/{_fmt(row.get('detect_ms_max'), 0)}",
            f"{_fmt(row.get('travel_mm_median'), 1)}/{_fmt(row.get('travel_mm_max'), 1)}",
            f"{_fmt(row.get('force_at_detection_N_median'), 0)}/{_fmt(row.get('force_at_detection_N_max'), 0)}",
            f"{_fmt(row.get('peak_force_N_median'), 0)}/{_fmt(row.get('peak_force_N_max'), 0)}",
        )
        print(" ".join(f"{str(c):>13}" for c in cells))
    for kind, row in report["kinds"].items():
        for method in ("point_mass", "start_bias"):
            if f"peak_Nm_free_{method}" in row and kind.startswith("holding"):
                print(f"{kind}, {method}: per-joint max |tau| without contact [N m] {np.round(row[f'peak_Nm_free_{method}'], 2).tolist()}")
        if "peak_Nm_expected_contact" in row:
            print(f"{kind}: per-joint max |tau| in expected contact [N m] {np.round(row['peak_Nm_expected_contact'], 2).tolist()}")
    sensitivity = ", ".join(f"{name} {v['median_N']:.0f} N (90 %: {v['p90_N']:.0f} N)" for name, v in report["force_to_detect"].items())
    print(f"smallest push the thresholds catch, median over poses and directions: {sensitivity}")
    residual = report["residual_free_motion_Nm"]
    if residual["median"] is not None:
        print(f"estimator residual in free motion over {residual['steps']} steps [N m]: median "
              f"{np.round(residual['median'], 4).tolist()}, max {np.round(residual['max'], 4).tolist()}")
    print(f"wall {report['wall_s']:.0f} s")
