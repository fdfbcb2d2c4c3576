# gcs-ilc default mission: the example of SPEC.md, flown on the embedded sitl-mock.
# Every key is explained once here; the paper_scenario*.yaml files use the same format.
# Try a variant without copying this file:  gcs-ilc simulate missions/default.yaml --set ilc.compensator.design=3

name: default                 # free text; names the run folder
sample_time_s: 0.1            # Ts: one command and one heading sample per 0.1 s (10 Hz)

# The repeated heading trajectory r, sampled at t_k = k * Ts from 0 to the last time.
# waypoints: [time_s, heading_deg], times from 0, strictly increasing, on the Ts grid,
# straight lines in between.  Alternatives:
#   reference: {sine: {amplitude_deg: 20, frequency_hz: 0.1, duration_s: 40, offset_deg: 0, phase_deg: 0}}
#   reference: {csv: ref.csv}   # columns time_s,heading_deg on the grid, path relative to this file
reference:
  waypoints: [[0, 0], [5, 30], [10, 30], [15, -20], [25, 0]]

# Nominal model P-hat of the closed-loop heading dynamics, num/den in powers of z^-1
# (eq. (20) of the paper: 0.01241 z^-1 / (0.9829 - 1.775 z^-1 + 0.8041 z^-2)).
# L and Δ are designed on it.  den[0] != 0 and all poles inside the unit circle.
# Or `model: identify`: fitted from trial 0 before learning (docs/identification.md), with
#   model: {identify: {orders: [2, 1, 1], excitation: {amplitude_deg: 5, duration_s: 10}}}
# for given orders (default auto) and a step excitation within safety: (default none).
model:
  num: [0, 0.01241]
  den: [0.9829, -1.775, 0.8041]

ilc:
  # Q filter: Butterworth low-pass (cutoff below Nyquist = 1/(2 Ts)), zero-phase by default;
  # edge: auto | hold | zero | odd | even = how the zero-phase pass treats the trial's ends
  # (auto: hold, or with noise_robust the rule of least noise gain; a written rule is kept).
  # Or an explicit causal filter {num: [...], den: [...], lead: 0}.
  Q: {lowpass: {cutoff_hz: 0.6, order: 2, zero_phase: true, edge: auto}}
  # Learning filter L: gain times the inverse of the model (method auto | exact | zpetc),
  # or explicit {num, den, lead: d} (output at t uses input up to t + d samples).
  L: {inverse_of: model, gain: 1.0, method: auto}
  # Compensatory filter Δ of eq. (12): {design: 1..4} as in Table 1, or {k: 1, m: 1, n: 2},
  # or none (traditional Q-filtered ILC, eq. (2) only), or auto (chosen by the predicted
  # final error over the model's uncertainty; `gcs-ilc check` shows the choice).
  compensator: {design: 2}
  sigma: 1.0e-5               # convergence threshold σ of eq. (6)
  # paper = eq. (6) as written; plateau = the noise-robust rule.  Over MAVLink even a noise-free
  # vehicle's heading arrives as float32, which makes ||e_j|| jitter by ~1e-5 relative once the
  # learning has converged: as large as sigma, so eq. (6) may fire at 0 deg and never at 80 deg.
  convergence: plateau
  plateau_tolerance: 0.02     # plateau rule: relative change of ||e_j|| counted as "flat"
  plateau_trials: 2           # plateau rule: that many flat trials in a row
  trials: 14                  # trials in the campaign (trial 0 has no learning signal)
  # guard: judge the first trial under each new Δ term against the converged error it was
  # built from (margin: 3 standard deviations of the noise, estimated from the trials); when it
  # is worse, halve the term's gain and fly again (down to 1/16, then withdraw the term and
  # freeze the law); and withdraw a term whose converged error is not below the last one.
  guard: true
  # noise_robust: one switch for fresh measurement noise (this mission has none, so it is off):
  #  - the first samples no command can change (the model's delay: e[0]) are not learned from;
  #  - a zero-phase Q with edge: auto gets the edge rule (hold|zero|even|odd) with the smallest
  #    finite-trial noise gain among those whose trial-to-trial map converges (`check` prints
  #    the choice; an edge rule written in Q is kept);
  #  - each Δ term is built from the mean error of the last `average_trials` trials;
  #  - convergence: plateau becomes `averaged`: the mean norm of the last K trials improved on
  #    the K before by less than plateau_tolerance plus 3 standard deviations of that
  #    difference (noise estimated from the trials). convergence: paper stays eq. (6).
  noise_robust: false
  average_trials: 2           # K of noise_robust (1..20)
  band_hz: 1.0                # band of interest for the checks (5), (9), (17)

# The vehicle that `fly` talks to.  connection: sitl = start the embedded sitl-mock (in
# lockstep: its clock advances one sample per setpoint), or a pymavlink URL such as
# udpin:0.0.0.0:14550.  backend: pymavlink | mavsdk.
# transport: stream (one position + yaw setpoint per sample, sent from the ground) | upload
# (the whole trial to an onboard player; the ideal mock has one built in, docs/onboard-players.md).
# start: takeoff = arm and take off to takeoff_altitude_m from the ground; airborne (the
# built-in default, for a real vehicle) = refuse unless armed, in the air and holding.
# This mission is for the embedded mock: never fly it on a real vehicle as it is (its takeoff,
# and its safety: section below, are not for one).
vehicle:
  connection: sitl
  backend: pymavlink
  transport: stream
  start: takeoff
  takeoff_altitude_m: 5.0
  # signing_key_file: key.hex   # MAVLink 2 signing: 64 hex characters (or signing_key_env: VAR)
  # At rest when the heading changes by less than rest_tolerance_deg per sample for
  # rest_samples consecutive samples.  Keep the tolerance above the heading noise and the
  # window long enough for the closed loop to settle: a trial that starts before the vehicle
  # is really at rest repeats badly and the learning chases the difference.  200 samples
  # (20 s at 10 Hz) leave the mock's P(z) within 1e-9 deg of rest; in lockstep they cost about
  # as much wall time as the trial (one round trip per step; ~0.1 s on the ideal vehicle).
  rest_tolerance_deg: 0.05
  rest_samples: 200
  rest_timeout_s: 120.0
  connect_timeout_s: 20.0
  # Vehicle silence (no heartbeat) that gcs-ilc rides through before it stops: commands are
  # retried meanwhile, and a trial the outage spoiled is flown again.  A telemetry radio
  # drops out for seconds at a time; 30 s is far longer than that.
  link_timeout_s: 30.0
  trial_retries: 3            # an invalid trial is flown again at most this many times
  # Our MAVLink ids (unset: pymavlink 255/190, MAVSDK 245/190; QGC and MAVProxy use 255/190
  # too).  gcs-ilc refuses to start when it hears another ground station with its ids.
  # gcs_system_id: 200
  # gcs_component_id: 190
  # lockstep: unset = measured from the vehicle's clock at connect (docs/vehicle-protocol.md)

# The simulated vehicle (`simulate`, and the sitl-mock that `fly` starts).
# autopilot: px4 | ardupilot (behave on the wire as that firmware does, docs/autopilots.md) |
# ideal (the simplified mock, not a real autopilot: per-step telemetry on the sample grid and
# a built-in upload player; the paper's scenarios fly it).
sitl:
  autopilot: px4
  plant:                      # true closed-loop dynamics P (defaults to model when absent)
    num: [0, 0.01241]
    den: [0.9829, -1.775, 0.8041]
  noise_std_deg: 0.0          # measurement noise on the reported heading (std, degrees)
  noise_frozen: false         # true: the same noise realisation every trial
  seed: 1

# Safety bounds.  These values are for sitl-mock, NOT for a real vehicle: they let the exact
# inverse of this mission's model through, and its learned command is violent (design 2 on this
# reference: the learning signal starts at 47.5 deg, so the first command of the learned trial
# jumps 47.5 deg away from the vehicle's resting heading at t = 0; it peaks at 81 deg and
# 951 deg/s; `gcs-ilc simulate missions/default.yaml`, then `gcs-ilc plot` shows it against
# these bounds).  Before flying a real vehicle, delete this section to get the built-in
# conservative bounds (45 deg, 45 deg, 180 deg/s; PX4's default yaw-rate limit is 200 deg/s,
# docs/defaults.md), lower ilc.L.gain or Q's cutoff until the learned command stays inside them,
# and look at the command figure of a simulated run first.
safety:
  # Bounds apply to the learning signal before a command is sent (never after).
  max_command_deviation_deg: 150.0  # |u - r| bound on any command
  max_learning_signal_deg: 150.0    # |s_j| bound
  max_learning_rate_deg_s: 1500.0   # |s_j[t] - s_j[t-1]| / Ts bound
  abort_error_growth: 10.0          # stop when ||e_j|| exceeds this times the best so far
  abort_on_mode_change: true        # stop when the vehicle leaves the commanded mode (pilot)
