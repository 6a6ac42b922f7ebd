# Synthetic cell of `agdo demo --still`: camera 0.751 m above the table, looking down.
camera:
  intrinsics: {width: 640, height: 480, fx: 612.4461714055814, fy: 613.0004760208734, ppx: 319.29781851181616, ppy: 239.67190568208275}
  T_world_camera: {x: 0.5, y: 0.0, z: 0.7505999999999999, qx: 0.7071067811865476, qy: -0.7071067811865476, qz: 0.0, qw: 0.0}
arms:
  left:
    T_world_base: {x: 0.0, y: 0.3, z: 0.0, qx: 0.0, qy: 0.0, qz: 0.0, qw: 1.0}
  right:
    T_world_base: {x: 0.0, y: -0.3, z: 0.0, qx: 0.0, qy: 0.0, qz: 0.0, qw: 1.0}
