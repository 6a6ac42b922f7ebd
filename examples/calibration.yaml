# Calibration of a two-arm Franka Research 3 cell with an Intel RealSense D435i looking
# straight down at the table, read by `agdo_core::geometry::Calibration::load`.
#
# World frame: origin on the table top between the two arm bases, +x away from the robot,
# +y to the robot's left, +z up. Each transform is written as easy_handeye writes it:
# translation x, y, z in metres and a unit quaternion qx, qy, qz, qw; T_a_b maps points of
# frame b into frame a.
description: two FR3 arms 0.6 m apart, D435i 0.9 m above the table
camera:
  # Colour stream at 640x480; depth is aligned to colour.
  intrinsics: {width: 640, height: 480, fx: 615.0, fy: 615.0, ppx: 320.0, ppy: 240.0}
  # Optical frame (x right, y down, z forward) 0.9 m above the table at x = 0.45 m, looking
  # down, image right towards the robot's right (-y), image down towards the robot (-x):
  # a half turn about the axis (1, -1, 0) / sqrt(2).
  T_world_camera: {x: 0.45, y: 0.0, z: 0.9, qx: 0.7071067811865476, qy: -0.7071067811865476, qz: 0.0, qw: 0.0}
arms:
  # Bases (link0) on the table, facing +x; each shoulder (reach centre) is 0.333 m above.
  left:
    T_world_base: {x: 0.0, y: 0.3, z: 0.0, qx: 0.0, qy: 0.0, qz: 0.0, qw: 1.0}
  right:
    T_world_base: {x: 0.0, y: -0.3, z: 0.0, qx: 0.0, qy: 0.0, qz: 0.0, qw: 1.0}
