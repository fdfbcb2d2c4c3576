# A short mission for the plot and report tests (tests/data/make_runs.py flies it).
# The paper's eq. (20) model and plant, a 6 s reference (61 samples).
name: short
sample_time_s: 0.1
reference:
  waypoints: [[0, 0], [2, 20], [4, 20], [6, 0]]
model:
  num: [0, 0.01241]
  den: [0.9829, -1.775, 0.8041]
ilc:
  Q: {lowpass: {cutoff_hz: 0.6, order: 2, zero_phase: true}}
  L: {inverse_of: model}
  compensator: {design: 1}
  sigma: 1.0e-5
  convergence: plateau       # the paper rule never fires here: the norm creeps up by 1e-6
  plateau_tolerance: 0.02
  plateau_trials: 2
  trials: 8
vehicle: {connection: sitl, backend: pymavlink, transport: upload}
sitl:
  plant:
    num: [0, 0.01241]
    den: [0.9829, -1.775, 0.8041]
  noise_std_deg: 0.0
  seed: 1
