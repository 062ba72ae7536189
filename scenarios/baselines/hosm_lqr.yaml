# A baseline from the field, beside the paper's cases (not in the paper): the paper's HOSM observer with the LQR in place of the DSMC.
# Plant, sensors, noise and excitation are those of scenarios/paper/hosm_fused.yaml;
# `smartbeam reproduce` runs every observer x controller combination over the paper's
# realisations ("Beyond the paper" in results/paper/REPORT.md).
name: hosm_lqr
description: HOSM observer on fused sensors I and II, LQR
seed: 1                      # seed of the measurement-noise generator

plant:
  tau: 0.01                  # sampling interval, s (paper Section 2)
  # A, B, E, C omitted: the paper's fourth-order beam model (Eq. 1).
  canonical: true            # simulate in the observable canonical form of Eq. 2

sensors:                     # both measure the beam's output row C
  - name: sensor_I
    # Measurement-noise variance, V^2: 10^-3.5 x the paper's stated 0.01 and 0.05
    # (Section 4), the scale at which smartbeam's Tables 3-5 come closest to the
    # printed ones (noise study of `smartbeam reproduce`, results/paper/REPORT.md).
    variance: 3.16227766e-06
  - name: sensor_II
    variance: 1.58113883e-05

fusion:
  enabled: true              # minimum-variance fusion (Eqs. 13-14) of all sensors

observer:
  kind: hosm
  A22s: 0.05                 # stable design parameter of Eq. 6; reproduces the printed G_l
  lam: 14                    # super-twisting gains of Eq. 12 (paper Section 4)
  W: 4
  rho: 0.5


controller:
  kind: lqr                  # discrete LQR by the DARE, u = -K xhat
  # Weight rule (Bryson's rule, not tuned towards a result): q_output = 1 / y_max^2 and
  # r = 1 / u_max^2, written relative to q_output = 1: r = (y_max / u_max)^2 with
  # y_max = 0.011467 V, the open loop's peak output, and u_max = 1.8026 V, the peak
  # control of the paper's HOSM + DSMC on fused data (scenarios/paper/hosm_fused.yaml,
  # seed 1). r = 4.05e-5; tests/test_baselines.py checks it against both runs.
  q_output: 1.0
  q_state: 0.0
  r: 4.05e-5
  feedforward: none

# Disturbance actuator drive, V. The paper gives frequencies and durations but
# no amplitude. 0.4 V is the largest round value for which the paper's gains
# satisfy the super-twisting sufficient conditions (Eq. 11) at 30.4 Hz:
# `smartbeam design` reports the bound (0.465 V). See docs/paper-notes.md.
excitation:
  - {kind: sine, frequency: 5.5, amplitude: 0.4, duration: 5.0}    # first mode, Hz, V, s
  - {kind: sine, frequency: 30.4, amplitude: 0.4, duration: 5.0}   # second mode
