name: quadruple_tank
description: >
  The quadruple-tank process of K. H. Johansson, "The quadruple-tank process: a multivariable laboratory
  process with an adjustable zero", IEEE Trans. Control Systems Technology 8(3), 2000, 456-465, with its
  parameters and its minimum-phase operating point P- (also in B. W. Bequette, Process Control, 2003,
  App. 14.1). Two pumps fill four tanks: pump 1 sends the share gamma1 of its flow k1 v1 to the lower tank 1
  and the rest to the upper tank 4, pump 2 sends gamma2 of k2 v2 to the lower tank 2 and the rest to the
  upper tank 3; tank 3 drains into tank 1 and tank 4 into tank 2 (Torricelli outflows a sqrt(2 g h)).
  States: the levels h1 ... h4 [cm]. Inputs: the pump voltages v1, v2 [V]. Outputs: the levels of the lower
  tanks h1, h2 [cm] (the rig measures 0.5 V/cm of them). Relative degree (1, 1) < n = 4: the upper tanks are
  internal dynamics, and the decoupling matrix diag(gamma1 k1 / A1, gamma2 k2 / A2) is constant. Holding
  h1 and h2, the two upper levels are left with zero dynamics whose linearization has the determinant
  p q (1 - (1 - gamma1)(1 - gamma2) / (gamma1 gamma2)), p, q > 0, and a negative trace: stable exactly when
  gamma1 + gamma2 > 1 (Johansson's minimum-phase setting; here 0.70 + 0.60). The operating point is the
  exact equilibrium at v1 = v2 = 3 V (the paper rounds it to h = 12.4, 12.7, 1.8, 1.4 cm).
states: [h1, h2, h3, h4]
inputs: [v1, v2]
outputs: [level1, level2]
parameters:
  A1: 28          # cross-section of tank 1 [cm^2]
  A2: 32          # of tank 2 [cm^2]
  A3: 28          # of tank 3 [cm^2]
  A4: 32          # of tank 4 [cm^2]
  a1: 0.071       # outlet hole of tank 1 [cm^2]
  a2: 0.057       # of tank 2 [cm^2]
  a3: 0.071       # of tank 3 [cm^2]
  a4: 0.057       # of tank 4 [cm^2]
  k1: 3.33        # pump 1 [cm^3/(V s)]
  k2: 3.35        # pump 2 [cm^3/(V s)]
  gamma1: 0.70    # share of pump 1's flow into tank 1 (valve setting at P-)
  gamma2: 0.60    # share of pump 2's flow into tank 2
  g0: 981         # gravity [cm/s^2]
f:
  - (-a1*sqrt(2*g0*h1) + a3*sqrt(2*g0*h3))/A1
  - (-a2*sqrt(2*g0*h2) + a4*sqrt(2*g0*h4))/A2
  - -a3*sqrt(2*g0*h3)/A3
  - -a4*sqrt(2*g0*h4)/A4
g:
  v1: [gamma1*k1/A1, 0, 0, (1 - gamma1)*k1/A4]
  v2: [0, gamma2*k2/A2, (1 - gamma2)*k2/A3, 0]
h: [h1, h2]
# the stored volumes' combinations that no pump changes (L_g eta = 0 for both inputs)
internal_coordinates: [gamma1*A4*h4 - (1 - gamma1)*A1*h1, gamma2*A3*h3 - (1 - gamma2)*A2*h2]
operating_point:
  h1: ((0.70*3.33*3 + 0.40*3.35*3)/0.071)**2/(2*981)
  h2: ((0.60*3.35*3 + 0.30*3.33*3)/0.057)**2/(2*981)
  h3: (0.40*3.35*3/0.071)**2/(2*981)
  h4: (0.30*3.33*3/0.057)**2/(2*981)
design:
  sample_time: 0.1
  reference_model:            # each lower tank: a first order of 20 s
    poles: [-0.05]
  tdc:
    b_hat: [0.1, 0.08]        # the diagonal; the decoupling matrix is diag(0.0833, 0.0628)
    delay: 0.1
  tdo:
    poles: [-2]
    alpha: 0.5
    delay: 0.3
  input_limits: [[0, 10], [0, 10]]   # the pumps' drive range [V] (assumed; the paper does not give it)
  check_region: {h1: [10, 16], h2: [10, 16], h3: [0.5, 5], h4: [0.5, 5]}
simulation:
  duration: 400
  # from the equilibrium, tank 1 steps 1 cm up at 10 s and tank 2 steps 1 cm up at 150 s
  reference: {kind: step, value: [13.26, 13.78], time: [10, 150]}
