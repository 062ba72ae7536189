# Parametric uncertainty: the observer and the controller are designed on the nominal
# finite-element beam (2 modes); every noise realisation simulates a beam whose modal
# frequencies, damping ratios and actuator and sensor gains are drawn anew (lognormal,
# mean 1, the relative standard deviations below; the draw has its own seeded stream,
# independent of the sensor noise, and metrics.json / each sweep row records it).
#
# Where does each observer/controller keep its performance? Sweep the level:
#   smartbeam sweep scenarios/physical/uncertain_beam.yaml --seeds 200 \
#     --grid plant.uncertainty.frequency=0,0.01,0.02,0.05,0.1 --out results/uncertainty
# and the same for uncertain_beam_hosm.yaml (the HOSM observer in place of the Kalman
# filter); summary.csv holds the attenuation per level.
# Measured (100 seeds a level): median attenuation 18.3 / 15.5 / 10.7 / 4.9 / 2.2 dB.
name: uncertain_beam
description: LQR on the 2-mode finite-element beam, modal parameters uncertain
seed: 1

plant:
  tau: 0.01
  model: beam
  modes: 2
  uncertainty:               # relative standard deviations of the simulated beam's
    frequency: 0.02          # natural frequencies,
    damping: 0.2             # damping ratios,
    actuator_gain: 0.05      # actuators' modal gains
    sensor_gain: 0.05        # and sensors' modal gains, mode by mode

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
  r: 9.7e-4                  # Bryson's rule on this beam (scenarios/physical/spillover_lqg.yaml)
  feedforward: none

excitation:
  - {kind: sine, frequency: 4.51, amplitude: 0.4, duration: 5.0}
  - {kind: sine, frequency: 24.6, amplitude: 0.4, duration: 5.0}
