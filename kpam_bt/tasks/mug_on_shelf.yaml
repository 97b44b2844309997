# Put a mug upright on the shelf (kPAM paper, Sec. 5.2): bottom_center at the target on the
# shelf surface (eq. 1), its axis upright (eq. 2, a cost); the yaw is left free.
name: mug_on_shelf
category: mug
tree: mug_on_shelf
scene:
  fixtures: [shelf]
  object_pose: upright
kpam:
  keypoints: [bottom_center, top_center]
  costs:
    - type: axis_alignment
      axis: [bottom_center, top_center]
      target_axis: [0.0, 0.0, 1.0]
      weight: 1.0
  constraints:
    - type: point_to_point     # 3 mm above the surface, so the mug drops onto it when released
      keypoint: bottom_center
      target: [0.0, 0.0, 0.003]
      frame: shelf/surface
      tolerance_m: 0.0
  approach:                    # from 10 cm above, straight down
    direction: [0.0, 0.0, 1.0]
    distance_m: 0.10
    frame: world
