# One of the six cases of the paper's Tables 3-5 (observer kind x observer input).
# All six share the plant, sensors, controller and excitation; run them with
#   smartbeam compare scenarios/paper/*.yaml
name: conventional_sensor_ii
description: conventional observer on sensor II, reaching-law DSMC (paper Tables 3-5)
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
  enabled: false             # no fusion: the observer reads one sensor
  sensor: sensor_II

observer:
  kind: luenberger           # conventional observer by pole placement (paper Section 4)
  poles: [0.3, 0.8, -0.3, -0.8]   # desired eigenvalues of Phi_tau - Ke C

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
