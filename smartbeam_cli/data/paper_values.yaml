# Values printed in the paper (Smart Structures and Systems, 2019: "Data fusion based
# improved HOSM observer for smart structure control"), transcribed with their place.
# Tests compare derived values with these at the printed precision; entries the
# derivation contradicts are listed under `misprints` and documented in
# docs/paper-notes.md. The engine never reads this file: only the tests and
# `smartbeam reproduce` (to set smartbeam's numbers beside the paper's) do.

tau: 0.01                         # Section 2, below Eq. 1

Phi_tau_first_column:             # Eq. 2 (observable canonical form; rest is shift structure)
  value: [1.2049, -0.7429, 1.1998, -0.9782]
  abs_tol: 0.00005                # printed to 4 decimals
  misprints: [1]                  # derived -0.74273; the printed Ke is consistent with -0.7427

Gamma_tau:                        # Eq. 2
  value: [-0.0042, 0.0008, -0.0014, 0.0064]
  abs_tol: 0.00005

E_tau:                            # Eq. 2
  value: [-0.00039, 0.00060, -0.00027, 0.000019]
  abs_tol: [0.000005, 0.000005, 0.000005, 0.0000005]
  misprints: [1, 2]               # element 2 is 10x too large, element 3 has the wrong sign

Ke:                               # Section 4, conventional observer
  poles: [0.3, 0.8, -0.3, -0.8]
  value: [1.2049, -1.4727, 1.1998, -0.9206]
  abs_tol: 0.00005

G_l:                              # Section 4, HOSM observer
  value: [1.0004, -1.426, 1.185, -0.9758]
  abs_tol: [0.00005, 0.0005, 0.0005, 0.00005]

G_n:                              # Section 4, HOSM observer; printed as C E_tau times Eq. 8's G_n
  value: [-0.0003906, 0.0000604, -0.0002699, 0.0000193]
  abs_tol: 0.00000005
  misprints: [2]                  # wrong sign, as in the printed E_tau

super_twisting: {lam: 14, W: 4, rho: 0.5}     # Section 4
sensor_variances: [0.01, 0.05]                # Section 4, V^2
controller:                                    # Section 4
  c: [-0.045, -0.255, -0.05, 1.0]
  q_tau: 0.01
  eps_tau: 0.001
  printed_law:                                 # u(k) = -[c Phi x - 0.0634 d - 0.99 s - 0.001 sgn(s)]
    s_coefficient: 0.99                        # = 1 - q_tau, matches
    d_coefficient: 0.0634                      # not reproduced: derived c E_tau / c Gamma_tau = 0.00123
excitation:                                    # Section 5
  frequencies_hz: [5.5, 30.4]
  durations_s: [5.0, 5.0]
natural_frequencies_hz: [5.5, 30.4]           # Table 1

# Tables 3-5 (Section 5), rows = observer input. Indices as printed; the paper does not
# define them further (smartbeam reads them as sums over the 1000 samples, see
# docs/paper-notes.md).
table3:                                        # observer output estimation: ISE, IAE
  hosm:
    sensor_I: {observer_ise: 27.8443, observer_iae: 136.5244}
    sensor_II: {observer_ise: 68.5397, observer_iae: 209.3923}
    fused: {observer_ise: 24.3319, observer_iae: 128.8671}
  luenberger:
    sensor_I: {observer_ise: 27.7668, observer_iae: 136.3279}
    sensor_II: {observer_ise: 68.4517, observer_iae: 209.3216}
    fused: {observer_ise: 23.9740, observer_iae: 127.9016}
table4:                                        # closed loop, HOSM observer
  sensor_I: {output_ise: 0.0398, output_iae: 5.0074, max_abs_output: 0.0182, max_abs_control: 7.8866}
  sensor_II: {output_ise: 0.1942, output_iae: 11.0232, max_abs_output: 0.0402, max_abs_control: 17.1623}
  fused: {output_ise: 0.0175, output_iae: 3.3488, max_abs_output: 0.012, max_abs_control: 5.1165}
table5:                                        # closed loop, conventional observer
  sensor_I: {output_ise: 0.0423, output_iae: 5.2023, max_abs_output: 0.0201, max_abs_control: 8.2549}
  sensor_II: {output_ise: 0.2060, output_iae: 11.4319, max_abs_output: 0.0440, max_abs_control: 17.7734}
  fused: {output_ise: 0.0271, output_iae: 4.1838, max_abs_output: 0.0162, max_abs_control: 6.6685}
