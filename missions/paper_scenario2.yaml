# Paper, Scenario 2 (Section 4.2): modelling uncertainty and measurement noise.
# L and Δ are designed on the nominal model P-hat of eq. (21); the vehicle is P of eq. (20).
# Measurement noise is frozen (the same realisation every trial) so that eq. (6)
# (convergence: paper) can hold; with fresh noise use convergence: plateau.
#   gcs-ilc simulate missions/paper_scenario2.yaml --set ilc.compensator.design=4
# Keys are explained in default.yaml.

name: paper-scenario-2
sample_time_s: 0.1
reference:
  waypoints: [[0, 0], [5, 30], [10, 30], [15, -20], [25, 0]]

model:                        # P-hat, eq. (21)
  num: [0, 0.01241]
  den: [0.7175, -1.292, 0.587]

ilc:
  Q: {lowpass: {cutoff_hz: 0.6, order: 2, zero_phase: true}}
  L: {inverse_of: model}
  compensator: {design: 1}
  sigma: 1.0e-5
  convergence: paper
  noise_robust: true          # measurement noise: see default.yaml (e[0] not learned, edge rule
  trials: 14                  # by noise gain, Δ from the mean of 2 trials)

vehicle:                     # rest: see default.yaml
  {connection: sitl, backend: pymavlink, transport: upload, rest_tolerance_deg: 0.1, rest_samples: 200}

sitl:
  plant:                      # the true vehicle P, eq. (20)
    num: [0, 0.01241]
    den: [0.9829, -1.775, 0.8041]
  noise_std_deg: 0.02         # std of the measurement noise on the reported heading
  noise_frozen: true
  seed: 1

safety:                       # see default.yaml: the exact inverse asks for large, fast commands
  max_command_deviation_deg: 150.0
  max_learning_signal_deg: 150.0
  max_learning_rate_deg_s: 1500.0
