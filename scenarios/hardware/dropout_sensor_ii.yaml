# Real hardware (not in the paper): sensor II gives no reading from 4 to 6 s.
# Everything else is scenarios/paper/hosm_fused.yaml; `smartbeam reproduce` runs the
# paper's six cases under each condition ("Real hardware" in results/paper/REPORT.md).
name: dropout_sensor_ii
description: HOSM observer on fused sensors, DSMC, a dropout of sensor II from 4 to 6 s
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
    faults:                  # sensor II gives no reading from 4 to 6 s
      - {kind: dropout, start: 4.0, duration: 2.0}

fusion:
  enabled: true              # minimum-variance fusion (Eqs. 13-14) of all sensors

observer:
  kind: hosm
  A22s: 0.05                 # stable design parameter of Eq. 6; reproduces the printed G_l
  lam: 14                    # super-twisting gains of Eq. 12 (paper Section 4)
  W: 4
  rho: 0.5

controller:
  kind: dsmc                 # Gao's reaching law, Eqs. 15-19
  c: [-0.045, -0.255, -0.05, 1.0]   # switching vector (paper Section 4)
  q_tau: 0.01                # q * tau
  eps_tau: 0.001             # epsilon * tau
  feedforward: none          # Eq. 20's d(k) term: none | estimated | measured

# Disturbance actuator drive, V. The paper gives frequencies and durations but
# no amplitude. 0.4 V is the largest round value for which the paper's gains
# satisfy the super-twisting sufficient conditions (Eq. 11) at 30.4 Hz:
# `smartbeam design` reports the bound (0.465 V). See docs/paper-notes.md.
excitation:
  - {kind: sine, frequency: 5.5, amplitude: 0.4, duration: 5.0}    # first mode, Hz, V, s
  - {kind: sine, frequency: 30.4, amplitude: 0.4, duration: 5.0}   # second mode
