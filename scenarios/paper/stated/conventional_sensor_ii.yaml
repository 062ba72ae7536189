# The paper as printed: scenarios/paper/conventional_sensor_ii.yaml with the measurement-noise
# covariances the paper states (Section 4: 0.01 and 0.05 V^2) instead of the shipped
# 10^-3.5 x those values. Side by side with the calibrated cases:
#   smartbeam compare scenarios/paper/stated/*.yaml
# At these covariances the closed loop is noise-dominated: the control vibrates the beam
# more than the open loop does (results/paper/REPORT.md, noise study).
name: conventional_sensor_ii_stated
description: conventional observer on sensor II, reaching-law DSMC (paper Tables 3-5)
seed: 1                      # seed of the measurement-noise generator

plant:
  tau: 0.01                  # sampling interval, s (paper Section 2)
  # A, B, E, C omitted: the paper's fourth-order beam model (Eq. 1).
  canonical: true            # simulate in the observable canonical form of Eq. 2

sensors:                     # both measure the beam's output row C
  - name: sensor_I
    variance: 0.01           # V^2, as stated (Section 4)
  - name: sensor_II
    variance: 0.05           # V^2, as stated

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
