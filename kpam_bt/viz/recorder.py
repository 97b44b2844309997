"""A rerun recording of the cell and of a trial, written to an .rrd file (every rerun call lives in kpam_bt/viz).

Entity layout (docs/architecture.md, Rerun layout):

    /                       static: RIGHT_HAND_Z_UP, AnnotationContext (class id per category,
                            keypoint id per keypoint name)
    world/robot/<link>      link pose per step, visual mesh (static)
    world/fixtures/<name>   static mesh
    world/objects/<name>    pose; mesh (static); keypoints (object frame, Points3D with keypoint ids)
    world/cameras/<cam>     X_WC and Pinhole; <cam>/rgb (Image), <cam>/depth (DepthImage, meter=1),
                            <cam>/mask (SegmentationImage: the segmented object, its category's class id),
                            <cam>/crop_box (Boxes2D: the network detector's crop)
    world/points/<name>     point clouds (world frame)
    world/perception/<name> estimated keypoints (world frame), radius growing with confidence
    world/kpam/targets      keypoint targets; world/kpam/T_action; world/kpam/moved (keypoints after T_action)
    world/plan/<name>       poses (axes) and trajectories (LineStrips3D)
    perception/<name>       the network detector's view of a look: crop (Image), crop_mask
                            (SegmentationImage), heatmaps/<keypoint> (Image, scaled to its peak),
                            confidence/<keypoint> (Scalars)
    bt/status               TextLog per tick
    metrics/<name>          Scalars
    timelines               tick (sequence) and sim_time (duration, seconds)

The file is written atomically: data streams into a hidden temporary file beside the target,
which `close()` renames into place; leaving the `with` block on an exception deletes it instead.
A recorder is always optional: code that records takes ``recorder: Recorder | None``.
"""

from __future__ import annotations

import os
import uuid
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import rerun as rr
import trimesh

from kpam_bt.transforms import transform_points
from kpam_bt.viz.geometry import link_meshes
from kpam_bt.world.camera import Observation
from kpam_bt.world.robot import Robot

KEYPOINT_RADIUS_M = (0.004, 0.012)  # radius at confidence 0 and at confidence 1
AXIS_LENGTH_M = 0.08
ROBOT_BASE_LINK = "panda_link0"  # pybullet's link -1 of panda.urdf


def _transform(X: np.ndarray) -> rr.Transform3D:
    return rr.Transform3D(translation=X[:3, 3], mat3x3=X[:3, :3])


def _mesh(mesh: trimesh.Trimesh) -> rr.Mesh3D:
    return rr.Mesh3D(
        vertex_positions=mesh.vertices,
        triangle_indices=mesh.faces,
        vertex_normals=mesh.vertex_normals,
        vertex_colors=mesh.visual.vertex_colors[:, :3],
    )


class Recorder:
    """Writes one .rrd file. `categories` maps each category name to its keypoint names (ids in that order)."""

    def __init__(self, path: str | Path, categories: Mapping[str, Sequence[str]], application_id: str = "kpam_bt"):
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._partial = self.path.with_name(f".{self.path.name}.{uuid.uuid4().hex[:8]}.partial")
        self.class_ids = {name: index + 1 for index, name in enumerate(sorted(categories))}
        self.keypoint_ids = {name: {kp: i for i, kp in enumerate(names)} for name, names in categories.items()}
        self.stream = rr.RecordingStream(application_id, recording_id=uuid.uuid4())
        self.stream.save(self._partial)
        self._logged_meshes: set[str] = set()
        self._robot_links: dict[str, int] | None = None  # entity -> pybullet link index, once meshes are logged
        self.stream.log("/", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
        self.stream.log(
            "/",
            rr.AnnotationContext(
                [
                    rr.ClassDescription(
                        info=(self.class_ids[name], name),
                        keypoint_annotations=[(i, kp) for i, kp in enumerate(categories[name])],
                    )
                    for name in sorted(categories)
                ]
            ),
            static=True,
        )

    def __enter__(self) -> Recorder:
        return self

    def __exit__(self, exc_type: type | None, *rest: object) -> None:
        if exc_type is None:
            self.close()
        else:
            self.stream.disconnect()
            self._partial.unlink(missing_ok=True)

    def close(self) -> None:
        """Finish the file and move it to `path` (the hidden partial file is removed if that fails)."""
        self.stream.flush()
        self.stream.disconnect()
        try:
            os.replace(self._partial, self.path)
        except OSError:
            self._partial.unlink(missing_ok=True)
            raise

    def set_time(self, tick: int, sim_time_s: float) -> None:
        """Stamp what follows with the executive's tick and the simulated time."""
        self.stream.set_time("tick", sequence=tick)
        self.stream.set_time("sim_time", duration=sim_time_s)

    def _log_base_mesh_once(self, entity: str, client: int, body: int) -> None:
        """The visual mesh of a single-link body, in its base frame, logged the first time only."""
        if entity not in self._logged_meshes:
            self.stream.log(entity, _mesh(link_meshes(client, body)[-1]), static=True)
            self._logged_meshes.add(entity)

    def log_robot(self, robot: Robot) -> None:
        """Every link of a kpam_bt.world.robot.Robot: meshes on the first call, link poses on each (base at the origin)."""
        if self._robot_links is None:
            self._robot_links = {}
            for link, mesh in link_meshes(robot.client, robot.body).items():
                entity = f"world/robot/{ROBOT_BASE_LINK if link < 0 else robot.link_names[link]}"
                self.stream.log(entity, _mesh(mesh), static=True)
                self._robot_links[entity] = link
        for entity, link in self._robot_links.items():
            self.stream.log(entity, _transform(np.eye(4) if link < 0 else robot.X_WL(link)))

    def log_fixture(self, name: str, client: int, body: int) -> None:
        """A static body whose base frame is the world frame (kpam_bt.world.fixtures builds them so)."""
        self._log_base_mesh_once(f"world/fixtures/{name}", client, body)

    def log_object(
        self, name: str, client: int, body: int, X_WO: np.ndarray, category: str, keypoints_O: Mapping[str, np.ndarray]
    ) -> None:
        """An object's pose X_WO now; on the first call also its mesh and ground-truth keypoints (frame O, static)."""
        entity = f"world/objects/{name}"
        if f"{entity}/mesh" not in self._logged_meshes:
            names = list(keypoints_O)
            points_O = np.array([keypoints_O[k] for k in names])
            self.stream.log(f"{entity}/keypoints", self._keypoints(category, names, points_O, np.ones(len(names))), static=True)
        self._log_base_mesh_once(f"{entity}/mesh", client, body)
        self.stream.log(entity, _transform(X_WO))

    def _keypoints(self, category: str, names: Sequence[str], points: np.ndarray, confidence: np.ndarray) -> rr.Points3D:
        low, high = KEYPOINT_RADIUS_M
        return rr.Points3D(
            points,
            radii=low + (high - low) * np.clip(confidence, 0.0, 1.0),
            class_ids=np.full(len(names), self.class_ids[category]),
            keypoint_ids=[self.keypoint_ids[category][kp] for kp in names],
            show_labels=True,
        )

    def log_keypoints(
        self, name: str, category: str, names: Sequence[str], p_W: np.ndarray, confidence: np.ndarray
    ) -> None:
        """Estimated keypoints in the world frame at world/perception/<name>, radius by confidence (0..1)."""
        self.stream.log(f"world/perception/{name}", self._keypoints(category, names, np.asarray(p_W), np.asarray(confidence)))

    def log_observation(self, observation: Observation) -> None:
        """A kpam_bt.world.camera.Observation: camera pose and intrinsics, RGB and metric depth."""
        entity = f"world/cameras/{observation.camera}"
        height, width = observation.depth.shape
        self.stream.log(entity, _transform(observation.X_WC))
        self.stream.log(entity, rr.Pinhole(image_from_camera=observation.K, resolution=[width, height], camera_xyz=rr.ViewCoordinates.RDF))
        self.stream.log(f"{entity}/rgb", rr.Image(observation.rgb))
        self.stream.log(f"{entity}/depth", rr.DepthImage(observation.depth, meter=1.0))

    def log_mask(self, camera: str, category: str, mask: np.ndarray) -> None:
        """An object mask (HxW bool) over a camera's image at world/cameras/<cam>/mask, as the category's class."""
        labels = np.asarray(mask, bool).astype(np.uint8) * np.uint8(self.class_ids[category])
        self.stream.log(f"world/cameras/{camera}/mask", rr.SegmentationImage(labels))

    def log_detection(self, name: str, category: str, camera: str, diagnostics: Any) -> None:
        """A network detector's view of one look (kpam_bt.perception.learned.detector.DetectionDiagnostics).

        At perception/<name>: the crop it saw (crop_rgb, h x w x 3 uint8), its mask (crop_mask), one
        heatmap per keypoint (heatmaps, P x h x w, each scaled to its own peak) and each keypoint's
        confidence; the crop's box (u0, v0, u1, v1) [px] on world/cameras/<camera>.
        """
        entity = f"perception/{name}"
        self.stream.log(f"{entity}/crop", rr.Image(np.asarray(diagnostics.crop_rgb, np.uint8)))
        crop_mask = np.asarray(diagnostics.crop_mask, bool).astype(np.uint8) * np.uint8(self.class_ids[category])
        self.stream.log(f"{entity}/crop_mask", rr.SegmentationImage(crop_mask))
        for keypoint, heatmap, confidence in zip(diagnostics.names, diagnostics.heatmaps, diagnostics.confidence):
            heatmap = np.nan_to_num(np.asarray(heatmap, float))
            peak = max(float(heatmap.max()), 1e-12)
            scaled = (255.0 * np.clip(heatmap / peak, 0.0, 1.0)).astype(np.uint8)
            self.stream.log(f"{entity}/heatmaps/{keypoint}", rr.Image(scaled, color_model="L"))
            self.stream.log(f"{entity}/confidence/{keypoint}", rr.Scalars(float(confidence)))
        box = rr.Boxes2D(array=np.asarray(diagnostics.box, float), array_format=rr.Box2DFormat.XYXY, labels=[name])
        self.stream.log(f"world/cameras/{camera}/crop_box", box)

    def log_points(self, name: str, points_W: np.ndarray, colors: np.ndarray | None = None, radius_m: float = 0.0015) -> None:
        """A point cloud (N, 3) in the world frame at world/points/<name>, optional uint8 colours (N, 3)."""
        self.stream.log(f"world/points/{name}", rr.Points3D(points_W, colors=colors, radii=radius_m))

    def log_kpam(
        self,
        targets_W: Mapping[str, np.ndarray],
        T_action: np.ndarray,
        keypoints_W: Mapping[str, np.ndarray] | None = None,
    ) -> None:
        """kPAM targets (world frame, labelled), T_action as axes, and, given the keypoints, where T_action moves them."""
        names = list(targets_W)
        self.stream.log("world/kpam/targets", rr.Points3D([targets_W[k] for k in names], labels=names, radii=0.006, colors=[255, 170, 0]))
        self.stream.log("world/kpam/T_action", _transform(T_action), rr.TransformAxes3D(AXIS_LENGTH_M))
        if keypoints_W:
            moved = transform_points(T_action, np.array([keypoints_W[k] for k in keypoints_W]))
            self.stream.log("world/kpam/moved", rr.Points3D(moved, labels=list(keypoints_W), radii=0.005, colors=[0, 200, 255]))

    def log_pose(self, name: str, X_W: np.ndarray) -> None:
        """A named pose (grasp, pregrasp, approach...) as axes at world/plan/<name>."""
        self.stream.log(f"world/plan/{name}", _transform(X_W), rr.TransformAxes3D(AXIS_LENGTH_M))

    def log_trajectory(self, name: str, points_W: np.ndarray) -> None:
        """A path (N, 3) in the world frame as a line strip at world/plan/<name>."""
        self.stream.log(f"world/plan/{name}", rr.LineStrips3D([np.asarray(points_W)], radii=0.002))

    def log_status(self, text: str, level: str = "INFO") -> None:
        """One line of behaviour-tree status at bt/status (levels: TRACE, DEBUG, INFO, WARN, ERROR)."""
        self.stream.log("bt/status", rr.TextLog(text, level=level))

    def log_scalar(self, name: str, value: float) -> None:
        """A scalar time series at metrics/<name>."""
        self.stream.log(f"metrics/{name}", rr.Scalars(float(value)))
