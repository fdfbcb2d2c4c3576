# Paper, Scenario 1 (Section 4.1): the ideal case. Model = plant = eq. (20), no noise,
# 14 trials, σ = 1e-5, reference #1. Sweep the designs of Table 1 with --set:
#   gcs-ilc simulate missions/paper_scenario1.yaml --set ilc.compensator.design=2
#   gcs-ilc simulate missions/paper_scenario1.yaml --set ilc.compensator=none   # traditional ILC
# The paper does not give Q, L or the reference exactly; these are our choices.
# Keys are explained in default.yaml.

name: paper-scenario-1
sample_time_s: 0.1
reference:
  waypoints: [[0, 0], [5, 30], [10, 30], [15, -20], [25, 0]]   # [time_s, heading_deg]

model:                        # P-hat = P, eq. (20)
  num: [0, 0.01241]
  den: [0.9829, -1.775, 0.8041]

ilc:
  Q: {lowpass: {cutoff_hz: 0.6, order: 2, zero_phase: true}}
  L: {inverse_of: model}
  compensator: {design: 1}    # 1..4 (Table 1), {k, m, n}, or none
  sigma: 1.0e-5
  convergence: paper
  trials: 14

vehicle:                     # rest: see default.yaml
  {connection: sitl, backend: pymavlink, transport: upload, rest_tolerance_deg: 0.1, rest_samples: 200}

sitl:
  plant:                      # eq. (20)
    num: [0, 0.01241]
    den: [0.9829, -1.775, 0.8041]
  noise_std_deg: 0.0
  seed: 1

safety:                       # see default.yaml: the exact inverse asks for large, fast commands
  max_command_deviation_deg: 150.0
  max_learning_signal_deg: 150.0
  max_learning_rate_deg_s: 1500.0
