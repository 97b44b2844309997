# Put a shoe on the shoe rack (kPAM paper, Sec. 5.1): L2 costs (eq. 6) from p1..p4 to the
# nominal sole of a 23.5 cm shoe centred on the rack, toe along the rack's +x (the middle of the
# category's 16-31 cm: a rigid action cannot put both ends of a shorter or longer sole on
# targets made for another length, and splits the difference, at most 3.75 cm each end); point-to-plane
# costs (eq. 8) keeping p2..p4 on the surface; a half-space (eq. 7) keeping all six keypoints
# above it. Targets sit 3 mm above the surface so the shoe is released just clear of it.
# p1..p4 lie almost on one line, so those terms leave the roll about it nearly free (a shoe on
# its side costs the same); a point-to-plane cost on p5 and p6 to the rack's vertical mid-plane
# keeps the shoe upright.
name: shoe_on_rack
category: shoe
tree: shoe_on_rack
scene:
  fixtures: [shoe_rack]
  object_pose: upright
kpam:
  keypoints: [toe_bottom, ball_bottom, arch_bottom, heel_bottom, heel_top, toe_top]
  costs:
    - type: point_to_point     # p1: the toe spring lifts the tip about 8 mm
      keypoint: toe_bottom
      target: [0.1175, 0.0, 0.011]
      frame: shoe_rack/surface
    - type: point_to_point     # p2
      keypoint: ball_bottom
      target: [0.0517, 0.0, 0.003]
      frame: shoe_rack/surface
    - type: point_to_point     # p3
      keypoint: arch_bottom
      target: [-0.0188, 0.0, 0.003]
      frame: shoe_rack/surface
    - type: point_to_point     # p4
      keypoint: heel_bottom
      target: [-0.1175, 0.0, 0.003]
      frame: shoe_rack/surface
    - type: point_to_plane
      keypoints: [ball_bottom, arch_bottom, heel_bottom]
      normal: [0.0, 0.0, 1.0]
      offset_m: 0.003
      frame: shoe_rack/surface
      weight: 1.0
    - type: point_to_plane     # p5, p6 over the centre line: the shoe stands upright
      keypoints: [heel_top, toe_top]
      normal: [0.0, 1.0, 0.0]
      offset_m: 0.0
      frame: shoe_rack/surface
      weight: 1.0
  constraints:
    - type: half_space         # -z <= -0.002: every keypoint at least 2 mm above the surface
      keypoints: all
      normal: [0.0, 0.0, -1.0]
      offset_m: -0.002
      frame: shoe_rack/surface
  approach:
    direction: [0.0, 0.0, 1.0]
    distance_m: 0.08
    frame: world
