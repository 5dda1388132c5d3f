# The 45 deg reference case of docs/kinematics.md: contacts at 45 deg latitude on a unit
# sphere, where the paper's Eq. 12 is off by up to 19.5 deg in direction. Compare:
#   atlas-cueing kinematics wheel-speeds configs/examples/paper-45deg.yaml --omega 0.1,-0.2,0.3
platform_id: paper45
geometry:
  ring:
    beta_deg: [0, 120, 240]
    r1x: 0.7071067811865476
    r1z: -0.7071067811865476
    rz: 0.1
