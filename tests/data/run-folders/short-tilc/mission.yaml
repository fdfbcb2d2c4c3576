# gcs-ilc mission, resolved (overrides applied)
name: short
sample_time_s: 0.1
reference:
  waypoints: [[0.0, 0.0], [2.0, 20.0], [4.0, 20.0], [6.0, 0.0]]
model:
  num: [0.0, 0.01241]
  den: [0.9829, -1.775, 0.8041]
ilc:
  Q:
    lowpass:
      cutoff_hz: 0.6
      order: 2
      zero_phase: true
      edge: hold
  L:
    inverse_of: model
    gain: 1.0
    method: auto
  compensator: none
  sigma: 1.0e-05
  convergence: plateau
  plateau_tolerance: 0.02
  plateau_trials: 2
  trials: 8
  guard: true
  band_hz: 1.0
vehicle:
  connection: sitl
  backend: pymavlink
  transport: upload
  signing_key_file: null
  signing_key_env: null
  rest_tolerance_deg: 0.01
  rest_samples: 5
  rest_timeout_s: 120.0
  connect_timeout_s: 20.0
  trial_retries: 3
  lockstep: null
sitl:
  plant:
    num: [0.0, 0.01241]
    den: [0.9829, -1.775, 0.8041]
  noise_std_deg: 0.0
  noise_frozen: false
  seed: 1
  initial_heading_deg: null
safety:
  max_command_deviation_deg: 150.0
  max_learning_signal_deg: 150.0
  max_learning_rate_deg_s: 1500.0
  abort_error_growth: 10.0
  abort_on_mode_change: true
