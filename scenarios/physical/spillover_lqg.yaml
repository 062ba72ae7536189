# Spillover: the observer and the controller are designed on a 2-mode model of the beam,
# the loop controls the 6-mode beam. The LQG (Kalman filter + LQR) below is designed by
# rule, not tuned: Bryson's rule r = (y_max / u_max)^2 with this beam's open-loop peak
# output on sensor_I under this drive (0.0561 V, scenarios/physical/beam_open_loop.yaml)
# and the paper's HOSM + DSMC peak control (1.8026 V, scenarios/paper/hosm_fused.yaml).
# Compare with spillover_design_6_modes.yaml, the same loop designed on all six modes
# (run each: the two fill the same table cells of `compare`). Measured (seed 1): at this
# r the 2-mode design attenuates by 17.9 dB (18.2 dB on a 2-mode beam; the 6-mode design:
# 15.7 dB); with more control authority, `--set controller.r=1e-5`, the unmodelled modes
# (up to 355 Hz, far above the 50 Hz Nyquist frequency: no anti-aliasing filter is
# modelled) spill over and the loop diverges, where the 6-mode design keeps 14.3 dB.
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
  r: 9.7e-4                  # (0.0561 V / 1.8026 V)^2, Bryson's rule as above
  feedforward: none

excitation:
  - {kind: sine, frequency: 4.51, amplitude: 0.4, duration: 5.0}
  - {kind: sine, frequency: 24.6, amplitude: 0.4, duration: 5.0}
