"""`kpam-bt bench ik`: our IK, pybullet's and Drake's on the same random reachable hand poses.

Targets are the hand poses (panda_hand) of configurations drawn uniformly within the joint limits,
so every one is reachable. Every solver starts from Q_HOME and is judged the same way: its answer
must lie within the joint limits and put the hand within 1e-5 m and 1e-4 rad of the target,
measured with our forward kinematics. Times are wall-clock per call, in milliseconds.

pybullet's calculateInverseKinematics is given the joint limits, ranges and rest poses (its
null-space variant), 200 iterations and a residual threshold of 1e-6 m. Drake's
InverseKinematics (SNOPT or IPOPT, whichever Drake picks) runs where pydrake imports; otherwise its
row is null. The published anchor is TRAC-IK on the Panda: 99.70 % success at 0.38 ms mean.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import time
from collections.abc import Callable, Iterator
from dataclasses import asdict, dataclass

import numpy as np

from kpam_bt.errors import UserInputError
from kpam_bt.motion.ik import IkConfig, pose_error, solve_ik
from kpam_bt.motion.kinematics import FINGER_WIDTH_MAX_M, HAND_FRAME, Q_HOME, PandaModel, panda_model

DEFAULT_COUNT = 10_000
PYBULLET_ITERATIONS = 200
PYBULLET_RESIDUAL_M = 1e-6
TRAC_IK_PANDA = {"success_rate": 0.9970, "mean_ms": 0.38}

# A solver maps a target X_WH (4x4) to arm angles, or None when it reports no solution.
Solver = Callable[[np.ndarray], "np.ndarray | None"]


@dataclass(frozen=True)
class IkBenchRow:
    success_rate: float  # fraction of targets solved to tolerance within the limits
    median_ms: float
    mean_ms: float


def random_targets(panda: PandaModel, count: int, seed: int) -> list[np.ndarray]:
    """X_WH of `count` configurations drawn uniformly within the joint limits."""
    rng = np.random.default_rng(seed)
    return [panda.fk(q, HAND_FRAME) for q in panda.arm_limits.sample(rng, count)]


def run_solver(solve: Solver, targets: list[np.ndarray], panda: PandaModel, config: IkConfig) -> IkBenchRow:
    """Time `solve` on every target and judge its answers by our forward kinematics.

    One untimed call first, so that one-off set-up (caches, imports) is not charged to the first target.
    """
    solve(targets[0])
    times_ms, solved = [], 0
    for X_WH in targets:
        start = time.perf_counter()
        q = solve(X_WH)
        times_ms.append(1e3 * (time.perf_counter() - start))
        if q is not None and panda.arm_limits.contains(q):
            position_error, rotation_error = pose_error(panda.fk(q, HAND_FRAME), X_WH)
            solved += position_error <= config.position_tolerance_m and rotation_error <= config.rotation_tolerance_rad
    return IkBenchRow(solved / len(targets), float(np.median(times_ms)), float(np.mean(times_ms)))


def ours(config: IkConfig) -> Solver:
    def solve(X_WH: np.ndarray) -> np.ndarray | None:
        return solve_ik(X_WH, frame=HAND_FRAME, q_seed=Q_HOME, config=config).q

    return solve


@contextlib.contextmanager
def pybullet_solver(panda: PandaModel) -> Iterator[Solver]:
    """pybullet's IK on its own DIRECT client (disconnected on exit)."""
    import pybullet

    from kpam_bt.transforms import to_pos_quat

    client = pybullet.connect(pybullet.DIRECT)
    body = pybullet.loadURDF(str(panda.urdf_path), useFixedBase=True, physicsClientId=client)
    joints = {
        pybullet.getJointInfo(body, index, physicsClientId=client)[1].decode(): index
        for index in range(pybullet.getNumJoints(body, physicsClientId=client))
    }
    arm = [joints[name] for name in panda.arm_limits.names]
    hand = next(
        index
        for index in range(pybullet.getNumJoints(body, physicsClientId=client))
        if pybullet.getJointInfo(body, index, physicsClientId=client)[12].decode() == HAND_FRAME
    )
    # calculateInverseKinematics works on every movable joint: the 7 arm joints, then the 2 fingers.
    lower = [*panda.arm_limits.lower, 0.0, 0.0]
    upper = [*panda.arm_limits.upper, FINGER_WIDTH_MAX_M / 2, FINGER_WIDTH_MAX_M / 2]
    ranges = [high - low for low, high in zip(lower, upper)]
    rest = [*Q_HOME, 0.0, 0.0]

    def solve(X_WH: np.ndarray) -> np.ndarray:
        for index, angle in zip(arm, Q_HOME):
            pybullet.resetJointState(body, index, angle, physicsClientId=client)
        position, quat_xyzw = to_pos_quat(X_WH)
        q = pybullet.calculateInverseKinematics(
            body,
            hand,
            position,
            quat_xyzw,
            lowerLimits=lower,
            upperLimits=upper,
            jointRanges=ranges,
            restPoses=rest,
            maxNumIterations=PYBULLET_ITERATIONS,
            residualThreshold=PYBULLET_RESIDUAL_M,
            physicsClientId=client,
        )
        return np.array(q[:7])

    try:
        yield solve
    finally:
        pybullet.disconnect(physicsClientId=client)


def drake_solver(panda: PandaModel, config: IkConfig) -> Solver | None:
    """Drake's InverseKinematics on the same URDF, or None where pydrake is not installed."""
    try:
        from pydrake.math import RigidTransform, RotationMatrix
        from pydrake.multibody.inverse_kinematics import InverseKinematics
        from pydrake.multibody.parsing import Parser
        from pydrake.multibody.plant import MultibodyPlant
        from pydrake.solvers import Solve
    except ImportError:
        return None
    plant = MultibodyPlant(time_step=0.0)
    parser = Parser(plant)
    parser.package_map().Add("meshes", str(panda.urdf_path.parent / "meshes"))
    parser.AddModels(str(panda.urdf_path))
    plant.WeldFrames(plant.world_frame(), plant.GetFrameByName("panda_link0"))
    plant.Finalize()
    hand = plant.GetFrameByName(HAND_FRAME)
    arm = [plant.GetJointByName(name).position_start() for name in panda.arm_limits.names]
    q_start = np.zeros(plant.num_positions())
    q_start[arm] = Q_HOME
    margin_m = config.position_tolerance_m / 2

    def solve(X_WH: np.ndarray) -> np.ndarray | None:
        X = RigidTransform(X_WH)
        ik = InverseKinematics(plant)
        ik.AddPositionConstraint(hand, np.zeros(3), plant.world_frame(), X.translation() - margin_m, X.translation() + margin_m)
        ik.AddOrientationConstraint(
            hand, RotationMatrix(), plant.world_frame(), X.rotation(), config.rotation_tolerance_rad / 2
        )
        ik.get_mutable_prog().SetInitialGuess(ik.q(), q_start)
        result = Solve(ik.prog())
        return result.GetSolution(ik.q())[arm] if result.is_success() else None

    return solve


def markdown_table(rows: dict[str, IkBenchRow | None], count: int) -> str:
    lines = [
        f"| IK solver ({count} random reachable Panda poses, 1e-5 m / 1e-4 rad) | success | median [ms] | mean [ms] |",
        "|---|---|---|---|",
    ]
    for name, row in rows.items():
        if row is None:
            lines.append(f"| {name} | not installed | - | - |")
        else:
            lines.append(f"| {name} | {100 * row.success_rate:.2f} % | {row.median_ms:.3f} | {row.mean_ms:.3f} |")
    lines.append(
        f"| TRAC-IK (published, Panda) | {100 * TRAC_IK_PANDA['success_rate']:.2f} % | - | {TRAC_IK_PANDA['mean_ms']:.2f} |"
    )
    return "\n".join(lines)


def main(args: argparse.Namespace) -> int:
    count = DEFAULT_COUNT if args.count is None else args.count
    if count < 1:
        raise UserInputError(f"--count: must be at least 1 for the ik benchmark (got {count})")
    panda, config = panda_model(), IkConfig()
    targets = random_targets(panda, count, args.seed)
    drake = drake_solver(panda, config)
    with pybullet_solver(panda) as pybullet_ik:
        rows = {
            "ours (kpam_bt.motion.ik)": run_solver(ours(config), targets, panda, config),
            "pybullet calculateInverseKinematics": run_solver(pybullet_ik, targets, panda, config),
            "Drake InverseKinematics": None if drake is None else run_solver(drake, targets, panda, config),
        }
    print(markdown_table(rows, count))
    if args.json:
        ours_row, pybullet_row, drake_row = rows.values()
        print(
            json.dumps(
                {
                    "ours": asdict(ours_row),
                    "pybullet": asdict(pybullet_row),
                    "drake": None if drake_row is None else asdict(drake_row),
                }
            )
        )
    return 0
