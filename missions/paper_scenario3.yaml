# Paper, Scenario 3: as scenario 2 (model eq. (21), plant eq. (20), frozen measurement noise)
# with a sinusoidal reference.
#   gcs-ilc simulate missions/paper_scenario3.yaml --set ilc.compensator.design=3
# Keys are explained in default.yaml.

name: paper-scenario-3
sample_time_s: 0.1
reference:                    # offset + amplitude * sin(2π f t + phase), t = 0 .. duration
  sine: {amplitude_deg: 20, frequency_hz: 0.1, duration_s: 40, offset_deg: 0, phase_deg: 0}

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
  noise_std_deg: 0.02
  noise_frozen: true
  seed: 1

safety:                       # see default.yaml: the exact inverse asks for large, fast commands
  max_command_deviation_deg: 150.0
  max_learning_signal_deg: 150.0
  max_learning_rate_deg_s: 1500.0
