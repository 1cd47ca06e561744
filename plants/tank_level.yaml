name: tank_level
description: >
  Two tanks in cascade (Torricelli outflow): a pump fills the upper tank, which drains through an
  orifice into the lower one, which drains through its own. The output is the lower tank's level h2
  in metres, measured from the tank's floor: 0.5 m at the operating point, not 0, and not rewritten
  as a deviation. Relative degree 2 (the pump reaches h2 through h1), b(x) = a1 sqrt(2 g) /
  (2 A1 A2 sqrt(h1)) / 1000, no zero dynamics. At rest the pump delivers the outflow,
  u0 = 1000 a2 sqrt(2 g h2) = 0.470 L/s at h2 = 0.5 m; the controller starts there (NAME_init_at).
states: [h1, h2]
inputs: [u]
outputs: [y]
parameters:
  A1: 0.02        # cross-section of the upper tank [m^2]
  A2: 0.02        # of the lower tank [m^2]
  a1: 1.5e-4      # orifice of the upper tank [m^2]
  a2: 1.5e-4      # of the lower tank [m^2]
  g0: 9.81        # gravity [m/s^2]
f:
  - -a1*sqrt(2*g0*h1)/A1
  - (a1*sqrt(2*g0*h1) - a2*sqrt(2*g0*h2))/A2
g: [1/(1000*A1), 0]           # u: the pump's flow in L/s
h: [h2]
operating_point: {h1: 0.5, h2: 0.5}
design:
  # tdc and tdo chosen by `iol-gen tune` (the best tracking of the designs with the largest margins whose
  # predicted std of u under the sensor noise below stays within 5 % of the pump's range)
  sample_time: 0.1
  reference_model:
    poles: [-0.05, -0.06]
  tdc:
    b_hat: 0.00916
    delay: 0.1
  tdo:
    poles: [-2.18, -2.18]
    alpha: 0.4
    delay: 0.2
  input_limits: [0, 1.5]      # the pump: off to 1.5 L/s
  precision: double
  check_region: {h1: [0.3, 0.9], h2: [0.3, 0.9]}
simulation:
  duration: 200
  reference: {kind: step, value: 0.6, time: 10}   # at rest at 0.5 m for 10 s, then 0.1 m up
  noise: {kind: uniform, amplitude: 0.0002, seed: 1}   # a level sensor: +-0.2 mm
