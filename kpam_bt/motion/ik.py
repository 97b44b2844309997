"""Inverse kinematics of the Panda's hand or tool frame: closed form, with the last joint as the free parameter.

The Panda has 7 joints for a 6-D pose, so its solutions form 1-D families. Fixing q7 leaves a
6-joint arm with a closed-form solution (the geometric idea of He & Liu 2021, "Analytical inverse
kinematics for Franka Emika Panda -- a geometrical solver for 7-DOF manipulators with unconventional
design"; the derivation below is ours, from the URDF's joint placements, which `_PandaGeometry`
reads from the model and checks):

1. The target pose of any frame fixed to link 7 gives X_W7. With q7 fixed, R_W6 = R_W7 Rz(q7)^T Rx(pi/2)^T
   and the wrist point (joints 5 and 6 intersect there) is O6 = O7 - a7 x6.
2. The shoulder (joints 1-3 intersect at S = (0, 0, d1)) is spherical, so |O6 - S| depends on q4 alone:
   |O6 - S|^2 = C0 + A cos q4 + B sin q4  ->  q4 = atan2(B, A) +- acos(...)  (two elbows).
3. R_W3 must turn the wrist vector w(q4) (seen in frame 3) into W = O6 - S, which leaves a rotation
   psi about W. psi follows from z6 . z5 = 0 (joint 6's axis is normal to joint 5's): with z5 =
   alpha w^ + beta (w^ x y3) in frame 3 and n = |z6 - (z6.W^) W^|, sin psi = alpha (z6.W^) / (beta n),
   two solutions. R_W3 = Rz(q1) Ry(q2) Rz(q3) gives (q1, q2, q3) twice (q2 and -q2).
4. R_46 = (R_W3 Rx(pi/2) Rz(q4))^T R_W6 = Ry(q5) Rz(q6) gives q5 and q6.

So one value of q7 yields up to 8 exact solutions. q7 is tried first at the seed's own value (the
solution nearest the seed, e.g. the current configuration, comes out when that q7 works), then a few
values just around it (a small move stays continuous where the seed's q7 runs into a limit), then on a
hierarchy of ever finer grids over its range (the first also holds the two limits, where the
solutions of targets near a limit live), each level in order of distance from the seed's q7.
The first q7 with solutions inside the joint limits wins; among its solutions the one nearest the
seed (in joint space) that passes the checks is returned. Every returned q is verified by Pinocchio
forward kinematics against the tolerances, and, when asked, by the self-collision checker.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np
import pinocchio as pin

from kpam_bt.errors import KpamBtError
from kpam_bt.motion.kinematics import Q_HOME, TOOL_FRAME, PandaModel, panda_model


class IkFrameError(KpamBtError):
    """IK was asked for a frame that is not fixed to the Panda's last link."""


@dataclass(frozen=True)
class IkConfig:
    position_tolerance_m: float = 1e-5
    rotation_tolerance_rad: float = 1e-4
    # q7 - q7_seed tried right after the seed's own q7, so that small moves stay on a continuous path
    q7_local_offsets_rad: tuple[float, ...] = (0.02, -0.02, 0.05, -0.05, 0.1, -0.1)
    q7_coarse_samples: int = 16  # the first grid over q7's range
    q7_levels: int = 4  # grids, each twice as fine: at most 1 + 6 + 2 + 16 * (2**4 - 1) = 249 values of q7
    avoid_self_collision: bool = False
    finger_width_m: float = 0.0  # the finger opening used by the self-collision check


@dataclass(frozen=True)
class IkResult:
    q: np.ndarray | None  # (7,) arm angles [rad] within the joint limits; None when no solution was found
    success: bool
    position_error_m: float  # |p_WF(q) - p_WTarget|; inf without a solution
    rotation_error_rad: float  # angle of R_WF(q)^T R_WTarget; inf without a solution
    q7_samples: int  # values of q7 (the free parameter) solved for
    rejected: int  # closed-form solutions inside the limits rejected (tolerance or self-collision)


def pose_error(X_WA: np.ndarray, X_WB: np.ndarray) -> tuple[float, float]:
    """(distance between the origins [m], rotation angle between the frames [rad])."""
    X_AB = pin.SE3(X_WA).actInv(pin.SE3(X_WB))
    return float(np.linalg.norm(X_AB.translation)), float(np.linalg.norm(pin.log3(X_AB.rotation)))


def _rot_x(angle: float) -> np.ndarray:
    c, s = math.cos(angle), math.sin(angle)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


@dataclass(frozen=True)
class _PandaGeometry:
    """The joint offsets [m] the closed form needs, read from the model's joint placements."""

    d1: float  # base to shoulder, along z
    d3: float  # shoulder to joint 4's frame, along the upper arm
    a4: float  # elbow offset before joint 4
    a5: float  # elbow offset after joint 4 (negative on the Panda)
    d5: float  # joint 4 to the wrist, along the forearm
    a7: float  # wrist to joint 7

    @classmethod
    def of(cls, model: pin.Model, joint_ids: tuple[int, ...]) -> _PandaGeometry:
        p = [model.jointPlacements[j].translation for j in joint_ids]
        geometry = cls(d1=p[0][2], d3=-p[2][1], a4=p[3][0], a5=p[4][0], d5=p[4][1], a7=p[6][0])
        half_pi = math.pi / 2
        expected = [
            ((0, 0, geometry.d1), 0.0),
            ((0, 0, 0), -half_pi),
            ((0, -geometry.d3, 0), half_pi),
            ((geometry.a4, 0, 0), half_pi),
            ((geometry.a5, geometry.d5, 0), -half_pi),
            ((0, 0, 0), half_pi),
            ((geometry.a7, 0, 0), half_pi),
        ]
        for joint_id, (translation, angle) in zip(joint_ids, expected):
            placement = model.jointPlacements[joint_id]
            if not (
                np.allclose(placement.translation, translation, atol=1e-9)
                and np.allclose(placement.rotation, _rot_x(angle), atol=1e-9)
            ):
                raise KpamBtError(
                    f"{model.names[joint_id]}: placement differs from the Panda layout the closed-form IK assumes"
                )
        return geometry


class _PandaIk:
    """The closed-form solver for one model; build once (see `_solver`)."""

    def __init__(self, panda: PandaModel):
        self.panda = panda
        g = self._geometry = _PandaGeometry.of(panda.model, panda.arm_joint_ids)
        # |O6 - S|^2 = C0 + A cos q4 + B sin q4
        A = 2.0 * (g.a4 * g.a5 + g.d3 * g.d5)
        B = 2.0 * (g.a5 * g.d3 - g.a4 * g.d5)
        self._q4_amplitude = math.hypot(A, B)
        self._q4_phase = math.atan2(B, A)
        self._q4_offset = g.a4**2 + g.a5**2 + g.d3**2 + g.d5**2
        self.lower = tuple(panda.arm_limits.lower.tolist())
        self.upper = tuple(panda.arm_limits.upper.tolist())
        self._joint7 = panda.arm_joint_ids[6]
        self._frames: dict[str, tuple[int, pin.SE3]] = {}
        self._q7_grids: dict[tuple[int, int], list[np.ndarray]] = {}

    def frame(self, name: str) -> tuple[int, pin.SE3]:
        """The frame's id and X_F7, joint 7's frame seen from it (the frame must be fixed to link 7)."""
        if name not in self._frames:
            frame_id = self.panda.frame_id(name)
            frame = self.panda.model.frames[frame_id]
            if frame.parentJoint != self._joint7:
                raise IkFrameError(f"IK frame {name!r} is not fixed to panda_link7 (use panda_hand or {TOOL_FRAME})")
            self._frames[name] = (frame_id, frame.placement.inverse())
        return self._frames[name]

    def _q7_levels(self, config: IkConfig) -> list[np.ndarray]:
        """The q7 grids: the limits and the centres of `q7_coarse_samples` cells, then each level's new centres."""
        key = (config.q7_coarse_samples, config.q7_levels)
        if key not in self._q7_grids:
            low, high = self.lower[6], self.upper[6]
            levels = [np.array([low, high])]
            for level in range(config.q7_levels):
                count = config.q7_coarse_samples * 2**level
                levels.append(low + (high - low) * (2 * np.arange(count) + 1) / (2 * count))
            self._q7_grids[key] = [np.concatenate(levels[:2]), *levels[2:]]
        return self._q7_grids[key]

    def q7_values(self, q7_seed: float, config: IkConfig) -> Iterator[float]:
        """The seed's q7 and values just around it, then the grids over q7's range, each nearest-first."""
        low, high = self.lower[6], self.upper[6]
        yield min(max(q7_seed, low), high)
        yield from (q7_seed + offset for offset in config.q7_local_offsets_rad if low <= q7_seed + offset <= high)
        for values in self._q7_levels(config):
            yield from values[np.argsort(np.abs(values - q7_seed))].tolist()

    def solutions(self, R_W7: list[list[float]], p_W7: list[float], q7: float) -> list[tuple[float, ...]]:
        """Every solution with this q7 that lies within the joint limits (up to 8)."""
        g, lower, upper = self._geometry, self.lower, self.upper
        c7, s7 = math.cos(q7), math.sin(q7)
        (r00, r01, r02), (r10, r11, r12), (r20, r21, r22) = R_W7
        x6 = (c7 * r00 - s7 * r01, c7 * r10 - s7 * r11, c7 * r20 - s7 * r21)
        y6 = (-r02, -r12, -r22)
        z6 = (s7 * r00 + c7 * r01, s7 * r10 + c7 * r11, s7 * r20 + c7 * r21)
        # W = O6 - S, the wrist seen from the shoulder
        Wx = p_W7[0] - g.a7 * x6[0]
        Wy = p_W7[1] - g.a7 * x6[1]
        Wz = p_W7[2] - g.a7 * x6[2] - g.d1
        L2 = Wx * Wx + Wy * Wy + Wz * Wz
        cos_q4_term = (L2 - self._q4_offset) / self._q4_amplitude
        if not -1.0 <= cos_q4_term <= 1.0:
            return []
        elbow = math.acos(cos_q4_term)
        L = math.sqrt(L2)
        Wx, Wy, Wz = Wx / L, Wy / L, Wz / L
        # U0, V0: an orthonormal basis normal to W^, U0 in the plane of W^ and z6
        z6_W = z6[0] * Wx + z6[1] * Wy + z6[2] * Wz
        ux, uy, uz = z6[0] - z6_W * Wx, z6[1] - z6_W * Wy, z6[2] - z6_W * Wz
        n = math.sqrt(ux * ux + uy * uy + uz * uz)
        if n < 1e-12:
            return []
        ux, uy, uz = ux / n, uy / n, uz / n
        vx, vy, vz = Wy * uz - Wz * uy, Wz * ux - Wx * uz, Wx * uy - Wy * ux
        found = []
        for q4 in (self._q4_phase + elbow, self._q4_phase - elbow):
            q4 = (q4 + math.pi) % (2 * math.pi) - math.pi
            if not lower[3] <= q4 <= upper[3]:
                continue
            c4, s4 = math.cos(q4), math.sin(q4)
            # w^: the wrist vector in frame 3, (wx, 0, wz); z5 in frame 3 is (-s4, 0, c4)
            wx, wz = g.a4 + g.a5 * c4 - g.d5 * s4, g.a5 * s4 + g.d5 * c4 + g.d3
            norm = math.hypot(wx, wz)
            wx, wz = wx / norm, wz / norm
            alpha, beta = -wx * s4 + wz * c4, wz * s4 + wx * c4
            if abs(beta) < 1e-12:
                continue
            sin_psi = alpha * z6_W / (beta * n)
            if not -1.0 <= sin_psi <= 1.0:
                continue
            cos_psi = math.sqrt(1.0 - sin_psi * sin_psi)
            for cp in (cos_psi, -cos_psi):
                # R_W3 = [W^, U, W^ x U] [w^, y, w^ x y]^T with U = cp U0 + sin_psi V0
                Ux, Uy, Uz = cp * ux + sin_psi * vx, cp * uy + sin_psi * vy, cp * uz + sin_psi * vz
                Xx, Xy, Xz = cp * vx - sin_psi * ux, cp * vy - sin_psi * uy, cp * vz - sin_psi * uz
                c0 = (Wx * wx - Xx * wz, Wy * wx - Xy * wz, Wz * wx - Xz * wz)  # column 0 of R_W3
                c2 = (Wx * wz + Xx * wx, Wy * wz + Xy * wx, Wz * wz + Xz * wx)  # column 2
                # N = R_W3^T R_W6, the entries R_46 needs
                N00 = c0[0] * x6[0] + c0[1] * x6[1] + c0[2] * x6[2]
                N01 = c0[0] * y6[0] + c0[1] * y6[1] + c0[2] * y6[2]
                N02 = c0[0] * z6[0] + c0[1] * z6[1] + c0[2] * z6[2]
                N12 = Ux * z6[0] + Uy * z6[1] + Uz * z6[2]
                N20 = c2[0] * x6[0] + c2[1] * x6[1] + c2[2] * x6[2]
                N21 = c2[0] * y6[0] + c2[1] * y6[1] + c2[2] * y6[2]
                N22 = c2[0] * z6[0] + c2[1] * z6[1] + c2[2] * z6[2]
                q5 = math.atan2(c4 * N02 + s4 * N22, -N12)
                q6 = math.atan2(-s4 * N00 + c4 * N20, -s4 * N01 + c4 * N21)
                if q6 < lower[5]:
                    q6 += 2 * math.pi
                if not (lower[4] <= q5 <= upper[4] and q6 <= upper[5]):
                    continue
                q1, q2, q3 = math.atan2(c2[1], c2[0]), math.atan2(math.hypot(c2[0], c2[1]), c2[2]), math.atan2(Uz, -c0[2])
                # the same R_W3 with q2 negated
                flipped = (q1 - math.copysign(math.pi, q1), -q2, q3 - math.copysign(math.pi, q3))
                for a1, a2, a3 in ((q1, q2, q3), flipped):
                    if lower[0] <= a1 <= upper[0] and lower[1] <= a2 <= upper[1] and lower[2] <= a3 <= upper[2]:
                        found.append((a1, a2, a3, q4, q5, q6, q7))
        return found


@functools.cache
def _solver() -> _PandaIk:
    return _PandaIk(panda_model())


def solve_ik(
    X_WTarget: np.ndarray,
    *,
    frame: str = TOOL_FRAME,
    q_seed: np.ndarray | None = None,
    config: IkConfig = IkConfig(),
) -> IkResult:
    """Arm angles that put `frame` (panda_hand, panda_tool or another frame fixed to link 7) at X_WTarget.

    `q_seed` (default Q_HOME), typically the current configuration, is where the search starts:
    the solution returned is the one nearest to it among the solutions of the first q7 that has any.
    An unreachable target gives success False (q None), not an exception.
    """
    solver = _solver()
    panda = solver.panda
    seed = Q_HOME if q_seed is None else np.asarray(q_seed, dtype=float)
    target = pin.SE3(np.asarray(X_WTarget, dtype=float))
    frame_id, X_F7 = solver.frame(frame)
    X_W7 = target * X_F7
    R_W7, p_W7 = X_W7.rotation.tolist(), X_W7.translation.tolist()
    checker = None
    if config.avoid_self_collision:
        from kpam_bt.motion.self_collision import self_collision_checker

        checker = self_collision_checker()
    samples = rejected = 0
    for q7 in solver.q7_values(float(seed[6]), config):
        samples += 1
        candidates = solver.solutions(R_W7, p_W7, q7)
        if not candidates:
            continue
        candidates = np.array(candidates)
        for q in candidates[np.argsort(((candidates - seed) ** 2).sum(axis=1))]:
            pin.forwardKinematics(panda.model, panda.data, panda.full_configuration(q))
            X_FTarget = pin.updateFramePlacement(panda.model, panda.data, frame_id).actInv(target)
            p_FTarget, w_FTarget = X_FTarget.translation, pin.log3(X_FTarget.rotation)
            position_error, rotation_error = math.sqrt(p_FTarget @ p_FTarget), math.sqrt(w_FTarget @ w_FTarget)
            if (
                position_error <= config.position_tolerance_m
                and rotation_error <= config.rotation_tolerance_rad
                and (checker is None or not checker.in_collision(q, config.finger_width_m))
            ):
                return IkResult(q, True, position_error, rotation_error, samples, rejected)
            rejected += 1
    return IkResult(None, False, math.inf, math.inf, samples, rejected)
