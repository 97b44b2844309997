# Hang a mug on the rack's peg by its handle (kPAM paper, Sec. 5.3): handle_center on the peg
# axis (eq. 1), and L2 costs (eq. 6) pulling top_center and bottom_center to where a nominal mug
# (10 cm tall, handle centre 5.5 cm off its axis at mid-height) hangs: the handle's hole axis
# along the peg, the body below the handle, the mug's axis horizontal and perpendicular to the
# peg, its opening towards the robot (so a rim grasp can reach it). In rack/peg_base +x is the
# peg axis (tilted 20 degrees up), +z is up-and-back, +y is horizontal.
name: mug_on_rack
category: mug
tree: mug_on_rack
scene:
  fixtures: [rack]
  object_pose: upright
kpam:
  keypoints: [top_center, bottom_center, handle_center]
  costs:
    - type: point_to_point
      keypoint: bottom_center
      target: [0.06, 0.05, -0.055]
      frame: rack/peg_base
      weight: 1.0
    - type: point_to_point
      keypoint: top_center
      target: [0.06, -0.05, -0.055]
      frame: rack/peg_base
      weight: 1.0
  constraints:
    - type: point_to_point     # 6 cm out along the 10 cm peg
      keypoint: handle_center
      target: [0.06, 0.0, 0.0]
      frame: rack/peg_base
      tolerance_m: 0.0
  approach:                    # 10 cm back out along the peg, then slide on
    direction: [1.0, 0.0, 0.0]
    distance_m: 0.10
    frame: rack/peg_base
