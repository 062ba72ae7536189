# The reference for spillover_lqg.yaml: the same LQG (Bryson's rule, as there), designed
# on all six modes of the finite-element beam it controls, so that no mode spills over.
name: spillover_design_6_modes
description: LQG designed on all 6 modes of the finite-element beam
seed: 1

plant:
  tau: 0.01
  model: beam
  modes: 6

design_model:                # what the observer and the controller know of the beam
  model: beam
  modes: 6

sensors:
  - name: sensor_I
    variance: 3.16227766e-06
  - name: sensor_II
    variance: 1.58113883e-05

fusion:
  enabled: false
  sensor: sensor_I

observer:
  kind: kalman
  form: current
  process_variance: auto

controller:
  kind: lqr
  q_output: 1.0
  q_state: 0.0
  r: 9.7e-4                  # (0.0561 V / 1.8026 V)^2, Bryson's rule as above
  feedforward: none

excitation:
  - {kind: sine, frequency: 4.51, amplitude: 0.4, duration: 5.0}
  - {kind: sine, frequency: 24.6, amplitude: 0.4, duration: 5.0}
