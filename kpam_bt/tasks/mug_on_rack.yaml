# Hang a mug on the rack's peg by its handle (kPAM paper, Sec. 5.3): handle_center on the peg
# axis (eq. 1), and L2 costs (eq. 6) pulling top_center and bottom_center to where a nominal mug
# (10 cm tall, handle centre 5.5 cm off its axis at mid-height) hangs at rest: the handle's hole
# axis along the peg, the body below the handle, the mug's axis perpendicular to the peg, its
# opening towards the robot (so a rim grasp can reach it) and tipped up by 8 degrees. Released,
# a mug settles with the top of its handle's opening on the peg and its centre of mass straight
# below that contact; a nominal mug's centre of mass is 1 cm below the handle (0.4 of its height:
# a thick bottom, an open top) and 7 cm in from the opening's far side, so its heavier bottom dips
# by atan(1/7) = 8 degrees (the median over train mugs 0-29 is 8.5). The rack's friction
# (0.4 x 0.9) only just holds a mug on a 20 degree peg, so a released mug also slides down the
# peg towards the post, to rest with its handle 3-4.5 cm out. Let go at this pose (train mugs 0-7,
# no robot), a mug's keypoints move 2-4 cm and its axis turns 2-16 degrees; from the horizontal
# axis 6 cm out they moved 3-5 cm and turned 4-21 degrees. Hung 4 cm out, they moved 1-3 cm, but
# the retreat from there passes configurations where the arm's IK jumps (2 of 8 test trials).
# In rack/peg_base +x is the peg axis (tilted 20 degrees up), +z is up-and-back, +y is horizontal.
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
      target: [0.05, 0.0419, -0.0614]
      frame: rack/peg_base
      weight: 1.0
    - type: point_to_point
      keypoint: top_center
      target: [0.05, -0.0571, -0.0475]
      frame: rack/peg_base
      weight: 1.0
  constraints:
    - type: point_to_point     # 5 cm out along the 10 cm peg
      keypoint: handle_center
      target: [0.05, 0.0, 0.0]
      frame: rack/peg_base
      tolerance_m: 0.0
  approach:                    # 10 cm back out along the peg, then slide on
    direction: [1.0, 0.0, 0.0]
    distance_m: 0.10
    frame: rack/peg_base
