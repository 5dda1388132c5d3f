# Four Mecanum wheels (rollers at 45 deg) under a 2.9 m sphere, 45 deg below the equator,
# drives along the local east direction. Over-determined: forward kinematics by least squares.
platform_id: mecanum4
geometry:
  wheels:
    - {contact: [1.0253048,  0.0,       -1.0253048], drive: [ 0.0, -1.0, 0.0], radius: 0.15, roller_angle_deg: 45}
    - {contact: [0.0,        1.0253048, -1.0253048], drive: [ 1.0,  0.0, 0.0], radius: 0.15, roller_angle_deg: 45}
    - {contact: [-1.0253048, 0.0,       -1.0253048], drive: [ 0.0,  1.0, 0.0], radius: 0.15, roller_angle_deg: 45}
    - {contact: [0.0,       -1.0253048, -1.0253048], drive: [-1.0,  0.0, 0.0], radius: 0.15, roller_angle_deg: 45}
