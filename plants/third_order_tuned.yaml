name: third_order_tuned
description: >
  Lee and Chang (1998), Sec. 4, Eq. (25): the third-order plant of Slotine and Li (1991),
  relative degree 2, b(x) = 3*x2**2 + 1 (the paper misprints x2**3), zero dynamics
  eta_dot = -eta for eta = x2 + x3. Design from Sec. 4; b_m = -a_m1 (unit DC gain).
states: [x1, x2, x3]
inputs: [u]
outputs: [y]
f: [x3 - x2**3, -x2, x1**2 - x3]
g: [0, -1, 1]
h: [x1]
internal_coordinates: [x2 + x3]
design:
  sample_time: 0.001
  reference_model:
    coefficients: [-4, -2]
    gain: 4
  tdc:
    b_hat: 2.62
    delay: 0.001
  tdo:
    poles: [-500, -500]
    alpha: 0.6
    delay: 0.004
  precision: double
simulation:
  duration: 10
  reference: {kind: step, value: 1.0}
  noise: {kind: uniform, amplitude: 0.0, seed: 0}
