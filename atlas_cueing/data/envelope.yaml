# The machine envelope of an Atlas platform: what the machine can physically do, fixed at
# install. Every config, from a file or over the API, is refused (exit 2 / HTTP 422, naming
# the field and the bound) when it asks for more. The API can read it (GET /api/v1/envelope)
# but never write it.
#
# Where it is read from: `--envelope FILE` on `run` / `serve`, else $ATLAS_CUEING_ENVELOPE,
# else <state-dir>/envelope.yaml if present, else the embedded default (this file's twin,
# atlas_cueing/data/envelope.yaml). Copy this file and edit it for your machine: it is read
# whole (unknown keys refused), nothing is merged from the default.
#
# SI units; per-axis values are x, y, z of W (x forward, y right, z down).

# The API may listen on a host other than loopback (127.0.0.0/8, ::1, localhost) only with
# this set here (or `--allow-remote-api` on the command line). The API itself cannot set it.
allow_remote_api: false

# Zenoh may listen (zenoh.listen), and the FlightGear bridge receive (source.udp_listen), on
# an address other than loopback only with this set here: a deployment across hosts.
allow_remote_network: false

# Absolute directories, besides the state directory, the config file's directory, the user
# data directory ($XDG_DATA_HOME/atlas-cueing, default ~/.local/share/atlas-cueing), the
# package data and the repository's configs/, where api.token_file and source.replay_file
# may live (symlinks and .. are resolved first; system directories are refused).
data_dirs: []

# Gantry: a config's gantry.limits must lie in [min, max] on every axis.
gantry:
  position_m:        {min: 0.01, max: [1.2, 1.2, 0.6]}    # stroke: half-travel about home
  velocity_m_s:      {min: 0.01, max: [1.5, 1.5, 1.0]}
  acceleration_m_s2: {min: 0.1,  max: [8.0, 8.0, 6.0]}
  jerk_m_s3:         {min: 1.0,  max: [80.0, 80.0, 60.0]}

# Sphere, in W (the drives section's max_sphere_*): |Omega|, |dOmega/dt|, |d2Omega/dt2|.
sphere:
  rate_rad_s:   {min: 0.05, max: 5.0}
  accel_rad_s2: {min: 0.1,  max: 15.0}
  jerk_rad_s3:  {min: 1.0,  max: 400.0}

# Wheels (the drives section's max_wheel_*).
wheel:
  speed_rad_s:  {min: 0.5, max: 80.0}
  accel_rad_s2: {min: 1.0, max: 250.0}

# Geometry: every wheel's radius, and the sphere's (|contact point|, or hypot(r1x, r1z)).
geometry:
  wheel_radius_m:  {min: 0.02, max: 0.5}
  sphere_radius_m: {min: 0.5,  max: 2.5}

# Sane ranges of every tuning parameter: dotted config field -> [min, max]; a vector field
# bounds each of its elements.
ranges:
  gantry.track_wn_rad_s:                  {min: 0.5,   max: 50.0}
  cueing.translational.gain:              {min: -2.0,  max: 2.0}
  cueing.translational.hp_wn_rad_s:       {min: 0.05,  max: 20.0}
  cueing.translational.hp_zeta:           {min: 0.1,   max: 5.0}
  cueing.translational.hp_break_rad_s:    {min: 0.01,  max: 10.0}
  cueing.tilt.gain:                       {min: 0.0,   max: 1.5}
  cueing.tilt.lp_wn_rad_s:                {min: 0.1,   max: 30.0}
  cueing.tilt.lp_zeta:                    {min: 0.1,   max: 5.0}
  cueing.tilt.rate_limit_deg_s:           {min: 0.1,   max: 30.0}
  cueing.tilt.convergence_1_s:            {min: 0.05,  max: 50.0}
  cueing.tilt.classical_max_deg:          {min: 1.0,   max: 60.0}
  cueing.tilt.compensation_gain:          {min: 0.0,   max: 1.5}
  cueing.rotational.gain:                 {min: -2.0,  max: 2.0}
  cueing.rotational.hp_wn_rad_s:          {min: 0.05,  max: 20.0}
  cueing.rotational.hp_zeta:              {min: 0.1,   max: 5.0}
  # the follow of rotations that turn the force with them (docs/cueing.md)
  cueing.follow.max_rate_rad_s:           {min: 0.1,   max: 5.0}
  cueing.follow.max_accel_rad_s2:         {min: 0.1,   max: 15.0}
  cueing.follow.max_jerk_rad_s3:          {min: 1.0,   max: 400.0}
  cueing.follow.coherence:                {min: 0.3,   max: 0.95}
  cueing.follow.floor_rad_s:              {min: 0.02,  max: 2.0}
  cueing.follow.measure_s:                {min: 0.05,  max: 5.0}
  cueing.follow.open_s:                   {min: 0.05,  max: 5.0}
  cueing.follow.lp_s:                     {min: 0.005, max: 0.5}
  cueing.follow.cut_deg:                  {min: 1.0,   max: 30.0}
  cueing.follow.close_1_s:                {min: 0.0,   max: 10.0}
  cueing.follow.track_wn_rad_s:           {min: 2.0,   max: 100.0}
  cueing.retune_blend_s:                  {min: 0.05,  max: 10.0}     # a live retune's blend
  # the mpc mode's planner (docs/cueing.md, "The MPC mode")
  cueing.mpc.step_s:                      {min: 0.01,  max: 0.5}
  cueing.mpc.steps:                       {min: 3,     max: 60}
  cueing.mpc.solve_every_s:               {min: 0.002, max: 0.2}
  cueing.mpc.latency_s:                   {min: 0.001, max: 0.1}
  cueing.mpc.max_plan_age_s:              {min: 0.005, max: 1.0}
  cueing.mpc.fallback_blend_s:            {min: 0.05,  max: 5.0}
  cueing.mpc.fallback_decay_s:            {min: 0.1,   max: 10.0}
  cueing.mpc.max_tilt_deg:                {min: 5.0,   max: 60.0}
  cueing.mpc.limit_fraction:              {min: 0.2,   max: 1.0}
  cueing.mpc.tilt_acceleration_limit_deg_s2: {min: 0.1, max: 200.0}
  cueing.mpc.weights.specific_force:      {min: 0.0,   max: 1.0e+4}
  cueing.mpc.weights.rotation:            {min: 0.0,   max: 1.0e+5}
  cueing.mpc.weights.position:            {min: 0.0,   max: 1.0e+3}
  cueing.mpc.weights.velocity:            {min: 0.0,   max: 1.0e+3}
  cueing.mpc.weights.jerk:                {min: 1.0e-8, max: 1.0}
  cueing.mpc.weights.tilt_acceleration:   {min: 1.0e-4, max: 1.0e+4}
  cueing.mpc.weights.terminal:            {min: 0.0,   max: 10.0}
  conditioning.process_noise_force:       {min: 1.0e-6,  max: 1.0e+6}   # (m/s^3)^2/Hz
  conditioning.process_noise_rate:        {min: 1.0e-6,  max: 1.0e+6}   # (rad/s^2)^2/Hz
  conditioning.measurement_noise_force:   {min: 1.0e-9,  max: 1.0e+3}   # (m/s^2)^2
  conditioning.measurement_noise_rate:    {min: 1.0e-12, max: 10.0}     # (rad/s)^2
  conditioning.max_extrapolation_s:       {min: 0.001, max: 2.0}
  conditioning.max_specific_force_m_s2:   {min: 20.0,  max: 500.0}    # |f_B| a vehicle can reach
  conditioning.max_body_rate_rad_s:       {min: 1.0,   max: 30.0}
  conditioning.max_specific_force_rate_m_s3: {min: 50.0, max: 1.0e+5}
  conditioning.max_body_accel_rad_s2:     {min: 5.0,   max: 5000.0}
  rates.control_hz:                       {min: 100.0, max: 5000.0}
  perception.canal.tL_s:                  {min: 0.1,   max: 100.0}
  perception.canal.tS_s:                  {min: 0.001, max: 10.0}
  perception.canal.tA_s:                  {min: 0.1,   max: 1000.0}
  perception.canal.threshold_deg_s:       {min: 0.0,   max: 50.0}
  perception.otolith.K:                   {min: 0.01,  max: 100.0}
  perception.otolith.tL_s:                {min: 0.1,   max: 100.0}
  perception.otolith.tS_s:                {min: 0.001, max: 10.0}
  perception.otolith.tA_s:                {min: 0.1,   max: 1000.0}
  perception.otolith.threshold_m_s2:      {min: 0.0,   max: 10.0}
  stages.source_timeout_ms:               {min: 10.0,  max: 10000.0}
  stages.command_timeout_ms:              {min: 2.0,   max: 500.0}
  stages.ride_through_ms:                 {min: 0.0,   max: 200.0}
  stages.stale_blend_s:                   {min: 0.05,  max: 30.0}
  stages.status_hz:                       {min: 0.1,   max: 50.0}
  source.sim_hz:                          {min: 10.0,  max: 2000.0}
  zenoh.tx_queue_batches:                 {min: 1.0,   max: 64.0}
