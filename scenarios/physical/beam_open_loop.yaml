# The paper's smart beam as a finite-element model (smartbeam_cli/beam.py), without control.
# Geometry and materials are the paper's Tables 1-2 and Section 2 (the defaults of
# `plant: {model: beam}`): an aluminium cantilever 450 x 13.5 x 1 mm with four PZT patches,
# sensors at 10 and 105 mm (bottom), the control actuator at 10 mm and the disturbance
# actuator at 375 mm (top). `smartbeam model` prints its frequencies: 4.51 and 24.60 Hz,
# 18-19 % below the paper's 5.5 and 30.4 Hz (docs/paper-notes.md). The drive is a sine at each
# of the model's own first two frequencies.
name: beam_open_loop
description: finite-element beam (6 modes), open loop
seed: 1

plant:
  tau: 0.01
  model: beam
  modes: 6                   # 12 states: the simulated beam keeps six bending modes
  # damping: [0.0204, 0.0020]  # modal damping (default: the paper model's, last repeated)

sensors:                     # each sensor is the bottom patch of its name
  - name: sensor_I
    variance: 3.16227766e-06   # as in scenarios/paper (V^2)
  - name: sensor_II
    variance: 1.58113883e-05

fusion:                      # the two sensors sit at different places: they measure
  enabled: false             # different quantities, and minimum-variance fusion of them
  sensor: sensor_I           # is refused; the observer reads the root sensor

observer:
  kind: kalman
  form: current
  process_variance: auto

controller: none

excitation:
  - {kind: sine, frequency: 4.51, amplitude: 0.4, duration: 5.0}
  - {kind: sine, frequency: 24.6, amplitude: 0.4, duration: 5.0}
