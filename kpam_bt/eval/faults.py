"""Injected faults (issue 11 §3): things that go wrong on a real cell, made to happen once in a trial.

    spec = parse_fault("nudge:0.03")                 # NAME[:PARAM]; a UserInputError lists the valid names
    result = run_trial("mug_on_shelf", 3, fault=spec)   # result.fault: what was injected, and when

A fault acts on the world or on one of the robot's components, never on the tree: the simulator
moves the object (`nudge`, `slip`, `knock_off`), the hand ignores a command (`gripper_no_close`), a
camera image is damaged (`depth_dropout`, `occlusion`), the perception stage's detector output is
corrupted (`keypoint_swap`), or the free-space planner fails a request (`planner_fail`). The tree
sees only the consequence, through what the robot senses (joint states, the gripper's width and
force, images, the external-torque estimate). Injection may read ground truth (the object's pose,
where it projects in an image): it is the runner's side of the robot interface.

Each fault fires once. Its triggers are stated in world terms (the first gripper command, the
object lifted and carried, the first capture of a camera, the n-th detection or planning request),
so the same seed injects at the same moment whatever tree runs. `Injection.events` records what was
done and when (simulated time), the run JSON's ``fault``.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, replace
from typing import Any

import numpy as np

from kpam_bt.errors import UserInputError

LIFTED_M = 0.05  # the object is carried once it is this much above where it rested ...
CARRIED_M = 0.05  # ... and this far (horizontally) from there
HELD_WIDTH_M = (0.001, 0.075)  # the fingers stopped between these: closed on something
SWAPPED_KEYPOINTS: dict[str, tuple[tuple[str, str], ...]] = {
    "mug": (("top_center", "bottom_center"),),
    "shoe": (("toe_bottom", "heel_bottom"), ("toe_top", "heel_top")),
}
"""Per category, the keypoint pairs a detector can mix up (a mug's ends, a shoe's toe and heel)."""


@dataclass(frozen=True)
class FaultKind:
    """One fault that ``--fault NAME[:PARAM]`` names: what it does, and its parameter's meaning, default and range."""

    name: str
    doc: str
    param_doc: str
    default: float
    low: float
    high: float
    integer: bool = False


@dataclass(frozen=True)
class FaultSpec:
    """A fault to inject: its kind's name and parameter (`parse_fault`); ``str()`` gives ``NAME:PARAM``."""

    name: str
    param: float

    def __str__(self) -> str:
        return f"{self.name}:{self.param:g}" if self.kind.param_doc else self.name

    @property
    def kind(self) -> FaultKind:
        return FAULT_KINDS[self.name]


def parse_fault(text: str, where: str = "--fault") -> FaultSpec:
    """``NAME`` or ``NAME:PARAM`` as a FaultSpec; anything else is a UserInputError naming `where` and the choices."""
    name, _, param_text = str(text).partition(":")
    if name not in FAULT_KINDS:
        listed = ", ".join(f"{kind.name}[:{kind.param_doc}]" if kind.param_doc else kind.name for kind in FAULT_KINDS.values())
        raise UserInputError(f"{where}: '{text}' is not a fault (one of: {listed})")
    kind = FAULT_KINDS[name]
    if not param_text:
        return FaultSpec(name, kind.default)
    if not kind.param_doc:
        raise UserInputError(f"{where}: '{text}': {name} takes no parameter (give '{name}')")
    try:
        param = float(param_text)
    except ValueError:
        param = float("nan")
    integral = not kind.integer or (np.isfinite(param) and param == int(param))
    if not (np.isfinite(param) and kind.low <= param <= kind.high and integral):
        what = "an integer" if kind.integer else "a number"
        raise UserInputError(
            f"{where}: '{text}': {name}'s parameter ({kind.param_doc}) must be {what} in {kind.low:g}..{kind.high:g}"
        )
    return FaultSpec(name, param)


# ---- the injections -----------------------------------------------------------------------------------------------


class Injection:
    """One trial's fault, live: the hooks SimRobot and the runner call (each does nothing unless overridden),
    and the events injected so far."""

    def __init__(self, spec: FaultSpec, cell: Any, seed: int):
        self.spec, self.cell = spec, cell
        self.rng = np.random.default_rng(seed)
        self.events: list[dict[str, Any]] = []
        self.X_WO_rest = cell.X_WO()  # where the object came to rest before the run

    @property
    def fired(self) -> bool:
        return bool(self.events)

    def note(self, what: str) -> None:
        self.events.append({"sim_time_s": round(self.cell.sim_time_s, 4), "what": what})

    def as_dict(self) -> dict[str, Any]:
        """The run JSON's ``fault``: ``{"spec", "name", "param", "injected", "events": [{"sim_time_s", "what"}]}``."""
        return {"spec": str(self.spec), "name": self.spec.name, "param": self.spec.param, "injected": self.fired,
                "events": list(self.events)}

    # SimRobot's hooks (kpam_bt.world.sim_robot.RobotFault)
    def after_step(self) -> None:
        """After each control step: a fault of the world acts on the cell."""

    def gripper_command(self, width_m: float, force_N: float) -> tuple[float, float] | None:
        """The hand's command as the hand carries it out (None: ignored)."""
        return width_m, force_N

    def observation(self, observation: Any) -> Any:
        """A capture as the camera delivers it."""
        return observation

    # The runner's wrappers of the robot's components
    def detector(self, detector: Any) -> Any:
        """The perception stage's keypoint detector as the skills get it."""
        return detector

    def planner(self, plan_motion: Callable[..., Any]) -> Callable[..., Any]:
        """The free-space planner as the motion primitives call it."""
        return plan_motion

    # Ground truth the injections use
    def carried(self) -> bool:
        """Whether the hand holds the object lifted and carried away from where it rested (simulator truth)."""
        X_WO, width = self.cell.X_WO(), self.cell.robot.gripper_width()
        moved_W = X_WO[:3, 3] - self.X_WO_rest[:3, 3]
        held = HELD_WIDTH_M[0] < width < HELD_WIDTH_M[1]
        return held and moved_W[2] >= LIFTED_M and float(np.linalg.norm(moved_W[:2])) >= CARRIED_M

    def move_object(self, X_WO: np.ndarray) -> None:
        from kpam_bt.world.objects.spawn import set_object_pose

        set_object_pose(self.cell.client, self.cell.bodies["object"], self.cell.asset, X_WO)


class Nudge(Injection):
    """As the hand is first commanded (the grasp begins, after perception), the object slides `param` m across the
    table in a direction the seed draws."""

    def gripper_command(self, width_m: float, force_N: float) -> tuple[float, float] | None:
        if not self.fired:
            angle = self.rng.uniform(-np.pi, np.pi)
            X_WO = self.cell.X_WO()
            X_WO[:2, 3] += self.spec.param * np.array([np.cos(angle), np.sin(angle)])
            self.move_object(X_WO)
            self.note(f"object slid {100 * self.spec.param:g} cm towards {np.degrees(angle):.0f} deg")
        return width_m, force_N


class Slip(Injection):
    """Once the object is carried, it turns `param` degrees in the closed hand about the fingers' closing axis (how a
    pinched object swings), in a direction the seed draws."""

    def after_step(self) -> None:
        from scipy.spatial.transform import Rotation

        from kpam_bt.transforms import inv, make_X

        if self.fired or not self.carried():
            return
        X_WT = self.cell.robot.X_WT()  # its y axis is the fingers' closing axis, its origin between the pads
        angle = np.radians(self.spec.param) * self.rng.choice([-1.0, 1.0])
        turn_T = make_X(Rotation.from_rotvec([0.0, angle, 0.0]).as_matrix())
        self.move_object(X_WT @ turn_T @ inv(X_WT) @ self.cell.X_WO())
        self.note(f"object turned {np.degrees(angle):.0f} deg in the hand about the fingers' axis")


class KnockOff(Injection):
    """Once the object is carried, it is knocked out of the hand: it leaves the fingers and drops from `param` m above
    where it rested, where it is now (next to the start area)."""

    def after_step(self) -> None:
        if self.fired or not self.carried():
            return
        X_WO = self.cell.X_WO()
        X_WO[2, 3] = self.X_WO_rest[2, 3] + self.spec.param
        self.cell.robot.drop_finger_contacts()
        self.move_object(X_WO)
        self.note(f"object knocked out of the hand, dropped from {100 * self.spec.param:g} cm")


class GripperNoClose(Injection):
    """The hand's first close command (to a width under 1 mm: grip whatever is between the fingers) is not carried
    out: the fingers stay where they are."""

    def gripper_command(self, width_m: float, force_N: float) -> tuple[float, float] | None:
        if self.fired or width_m >= 0.001:
            return width_m, force_N
        self.note("the hand did not close")
        return None


class ImageDamage(Injection):
    """The first capture of the wrist camera is damaged over a disc around where the object projects (simulator
    truth): `param` times the radius of its bounding box's image."""

    CAMERA = "wrist"
    damage = ""  # what the damage is, as the event names it

    def observation(self, observation: Any) -> Any:
        if self.fired or observation.camera != self.CAMERA:
            return observation
        from kpam_bt.transforms import inv, transform_points

        corners_O = np.array([[x, y, z] for x in self.cell.asset.bounds_O[:, 0] for y in self.cell.asset.bounds_O[:, 1]
                              for z in self.cell.asset.bounds_O[:, 2]])
        corners_C = transform_points(inv(observation.X_WC) @ self.cell.X_WO(), corners_O)
        pixels = (observation.K @ corners_C.T).T
        uv = pixels[:, :2] / pixels[:, 2:3]
        centre, radius = uv.mean(axis=0), self.spec.param * 0.5 * float(np.linalg.norm(uv.max(axis=0) - uv.min(axis=0)))
        rows, columns = np.indices(observation.depth.shape)
        disc = (columns - centre[0]) ** 2 + (rows - centre[1]) ** 2 <= radius**2
        self.note(f"{self.CAMERA} image: {self.damage} over {int(disc.sum())} pixels around the object")
        return self.damaged(observation, disc)

    def damaged(self, observation: Any, disc: np.ndarray) -> Any:
        raise NotImplementedError


class DepthDropout(ImageDamage):
    __doc__ = ImageDamage.__doc__ + " The depth there is lost (0, no return)."
    damage = "depth lost"

    def damaged(self, observation: Any, disc: np.ndarray) -> Any:
        depth = observation.depth.copy()
        depth[disc] = 0.0
        return replace(observation, depth=depth)


class Occlusion(ImageDamage):
    __doc__ = ImageDamage.__doc__ + " A grey blob 12 cm in front of the lens covers it (a cable, a hand)."
    damage = "occluded by a blob 12 cm from the lens"
    BLOB_DEPTH_M = 0.12
    BLOB_RGB = (90, 90, 90)

    def damaged(self, observation: Any, disc: np.ndarray) -> Any:
        depth, rgb = observation.depth.copy(), observation.rgb.copy()
        depth[disc] = self.BLOB_DEPTH_M
        rgb[disc] = self.BLOB_RGB
        return replace(observation, depth=depth, rgb=rgb)


class KeypointSwap(Injection):
    """The `param`-th keypoint detection of the run (1: the first look) mixes up the category's end keypoints (a mug's
    top and bottom centres, a shoe's toe and heel): positions, confidences and covariances swapped."""

    def __init__(self, spec: FaultSpec, cell: Any, seed: int):
        super().__init__(spec, cell, seed)
        self.detections = 0

    def detector(self, detector: Any) -> Any:
        return _SwappingDetector(detector, self)

    def swapped(self, estimate: Any) -> Any:
        self.detections += 1
        if self.detections != int(self.spec.param):
            return estimate
        order = list(range(len(estimate.names)))
        pairs = [(a, b) for a, b in SWAPPED_KEYPOINTS.get(self.cell.asset.category, ()) if {a, b} <= set(estimate.names)]
        for a, b in pairs:
            i, j = estimate.index(a), estimate.index(b)
            order[i], order[j] = j, i
        covariance = None if estimate.covariance_W is None else estimate.covariance_W[order]
        self.note(f"detection {self.detections} ({estimate.camera}): " + ", ".join(f"{a} <-> {b}" for a, b in pairs))
        return replace(estimate, p_W=estimate.p_W[order], confidence=estimate.confidence[order], covariance_W=covariance)


@dataclass(frozen=True, eq=False)
class _SwappingDetector:
    """A keypoint detector whose outputs pass through a KeypointSwap (every detector of a run shares its count)."""

    inner: Any
    swap: KeypointSwap

    @property
    def source(self) -> str:
        return self.inner.source

    @property
    def last_diagnostics(self) -> Any:
        return getattr(self.inner, "last_diagnostics", None)

    def detect(self, observation: Any, object_mask: np.ndarray) -> Any:
        return self.swap.swapped(self.inner.detect(observation, object_mask))


class PlannerFailure(Injection):
    """The `param`-th free-space planning request of the run (1: the first, the move to the first grasp's pregrasp)
    finds no path (the planner gave up)."""

    def __init__(self, spec: FaultSpec, cell: Any, seed: int):
        super().__init__(spec, cell, seed)
        self.requests = 0

    def planner(self, plan_motion: Callable[..., Any]) -> Callable[..., Any]:
        from kpam_bt.motion.planner import NoPathFound

        def planned(*args: Any, **kwargs: Any) -> Any:
            self.requests += 1
            if self.requests == int(self.spec.param):
                self.note(f"planning request {self.requests} failed")
                raise NoPathFound("the planner found no path in its time (injected fault)")
            return plan_motion(*args, **kwargs)

        return planned


_INJECTIONS: dict[str, tuple[type[Injection], str, float, float, float, bool]] = {
    "nudge": (Nudge, "DISTANCE_M", 0.03, 0.005, 0.15, False),
    "slip": (Slip, "DEGREES", 15.0, 1.0, 90.0, False),
    "gripper_no_close": (GripperNoClose, "", 0.0, 0.0, 0.0, False),
    "depth_dropout": (DepthDropout, "RADIUS_FRACTION", 1.0, 0.1, 3.0, False),
    "occlusion": (Occlusion, "RADIUS_FRACTION", 0.6, 0.1, 3.0, False),
    "keypoint_swap": (KeypointSwap, "NTH_DETECTION", 1.0, 1.0, 100.0, True),
    "planner_fail": (PlannerFailure, "NTH_REQUEST", 1.0, 1.0, 100.0, True),
    "knock_off": (KnockOff, "DROP_HEIGHT_M", 0.02, 0.0, 0.2, False),
}
FAULT_KINDS: dict[str, FaultKind] = {
    name: FaultKind(name, (cls.__doc__ or "").split("\n\n")[0].replace("\n", " "), param, default, low, high, integer)
    for name, (cls, param, default, low, high, integer) in _INJECTIONS.items()
}
"""Every fault ``--fault`` knows, by name."""


def injection(spec: FaultSpec, cell: Any, seed: int) -> Injection:
    """The live fault of one trial on `cell` (its seed draws the fault's random choices)."""
    return _INJECTIONS[spec.name][0](spec, cell, seed)
