# Spillover: the observer and the controller are designed on a 2-mode model of the beam,
# the loop controls the 6-mode beam. The LQG (Kalman filter + LQR) below is designed by
# rule, not tuned: Bryson's rule r = (y_max / u_max)^2 with this beam's open-loop peak
# output on sensor_I (1.1 mV, scenarios/physical/beam_open_loop.yaml) and the paper's
# 1.8 V of control. Compare with spillover_design_6_modes.yaml, the same loop designed on
# all six modes (run each: the two fill the same table cells of `compare`). Measured
# (seed 1): designed on 2 modes the loop keeps the 2- to 5-mode beams stable (+21 dB) and
# destabilises the 6-mode one (-873 dB): mode 6, 355 Hz, lies far above the 50 Hz
# Nyquist frequency (aliased to 45 Hz; no anti-aliasing filter is modelled). Designed on
# all six modes: +13.9 dB.
name: spillover_lqg
description: LQG designed on 2 modes, on the 6-mode finite-element beam
seed: 1

plant:
  tau: 0.01
  model: beam
  modes: 6

design_model:                # what the observer and the controller know of the beam
  model: beam
  modes: 2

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
  r: 4.0e-7                  # (0.00114 V / 1.8 V)^2, Bryson's rule as above
  feedforward: none

excitation:
  - {kind: sine, frequency: 4.53, amplitude: 0.4, duration: 5.0}
  - {kind: sine, frequency: 24.68, amplitude: 0.4, duration: 5.0}
