# The paper's printed 4-state model (Eq. 1) as the design model, the finite-element beam
# as the plant: the situation of a real experiment, where the identified model is not the
# structure. Its sensor_I row is the printed C; the paper's identified model and the
# physical beam differ in frequency (5.5 / 30.4 Hz against 4.51 / 24.60 Hz) and in gain
# (`smartbeam model` prints the frequencies of both, and the beam's modal gains), and the
# loop shows what that costs.
name: paper_model_on_beam
description: HOSM observer + LQR designed on the paper's model, on the finite-element beam
seed: 1

plant:
  tau: 0.01
  model: beam
  modes: 2

design_model:
  model: matrices            # A, B, E, C left out: the paper's printed model
  canonical: true

sensors:
  - name: sensor_I
    variance: 3.16227766e-06
  - name: sensor_II
    variance: 1.58113883e-05

fusion:
  enabled: false
  sensor: sensor_I

observer:
  kind: hosm
  A22s: 0.05
  lam: 14
  W: 4
  rho: 0.5

controller:
  kind: lqr
  q_output: 1.0
  q_state: 0.0
  r: 4.05e-5                 # the paper-model baseline's (scenarios/baselines/hosm_lqr.yaml)
  feedforward: none

excitation:
  - {kind: sine, frequency: 4.51, amplitude: 0.4, duration: 5.0}
  - {kind: sine, frequency: 24.6, amplitude: 0.4, duration: 5.0}
