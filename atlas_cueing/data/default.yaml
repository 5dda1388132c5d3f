# The default Atlas platform. SI units; frames: W at the sphere centre, x fwd, y right, z down.
platform_id: atlas1

geometry:
  # Three omni-wheels 120 deg apart under a 2.9 m sphere (radius 1.45 m), on the contact
  # latitude atan(sqrt 2) = 54.7356 deg below the equator: the isotropic design, where the
  # moment arms are orthogonal (condition number 1) and the paper's Eq. 12 is exact.
  ring:
    beta_deg: [0, 120, 240]
    r1x: 0.8371565      # 1.45 / sqrt(3)  [m]
    r1z: -1.1839200     # -1.45 * sqrt(2/3) [m]: above the centre (z is down)
    rz: 0.125           # wheel radius [m]
    roller_angle_deg: 90

gantry:
  limits:
    position_m: [1.0, 1.0, 0.5]
    velocity_m_s: [1.2, 1.2, 0.8]
    acceleration_m_s2: [6.0, 6.0, 5.0]
    jerk_m_s3: [60.0, 60.0, 50.0]

cueing:
  mode: unlimited
  # From `atlas-cueing tune` (docs/cueing.md, "Fidelity"): a gentle gantry, roll and
  # pitch onsets at the vehicle's rate for ~60 ms returned below the canal threshold,
  # tilt at the canal threshold (2 deg/s). The x and z high-pass corners are kept at 0.8
  # and 1.0 rad/s (the tuner's 2 and 3 rad/s follow live input's jitter to the jerk limit).
  translational:
    gain: [0.2, 0.2, 0.16]
    hp_wn_rad_s: [0.8, 0.42, 1.0]
    hp_zeta: [1.0, 1.0, 1.0]
    hp_break_rad_s: [0.2, 0.2, 0.2]
  tilt:
    gain: 1.0
    lp_wn_rad_s: 8.0
    lp_zeta: 1.0
    rate_limit_deg_s: 2.0
    convergence_1_s: 1.0
    compensation_gain: 0.2
  rotational:
    gain: [1.0, 1.0, 1.0]
    hp_wn_rad_s: [3.0, 3.0, 1.0]
    hp_zeta: [3.0, 3.0, 1.0]

rates:
  control_hz: 1000
