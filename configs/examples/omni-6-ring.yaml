# Six omni-wheels on one ring at the isotropic latitude (redundant drive, least-squares forward).
platform_id: omni6
geometry:
  ring:
    beta_deg: [0, 60, 120, 180, 240, 300]
    r1x: 0.8371565
    r1z: -1.1839200
    rz: 0.125
