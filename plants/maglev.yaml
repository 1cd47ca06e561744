name: maglev
description: >
  Voltage-driven magnetic levitation of a steel ball under an electromagnet, the textbook model
  (Woodson and Melcher 1968; Marquez, Nonlinear Control Systems, 2003, magnetic suspension): the
  magnet pulls with F = k i^2 / x^2 at gap x, singular at x = 0, gravity pulls down, and the coil
  is a resistance in series with a constant inductance driven by the amplifier's voltage. States:
  gap x [m] (magnet face to ball, positive downward), velocity v [m/s], coil current i [A].
  Output: the gap, 8 mm at the operating point, where the current k i0^2 / x0^2 = m g holds the ball
  (i0 = x0 sqrt(m g / k) = 0.792 A, u0 = R i0 = 7.92 V). Relative degree 3 = n, b = -2 k i / (m L x^2):
  singular at x = 0 and 0 at i = 0. Open loop unstable (sqrt(2 g / x0) = 49.5 rad/s).
states: [x, v, i]
inputs: [u]
outputs: [gap]
parameters:
  m: 0.05         # ball mass [kg] (a 23 mm steel ball)
  k: 5.0e-5       # magnet constant [N m^2 / A^2]
  g0: 9.81        # gravity [m/s^2]
  R: 10           # coil resistance [ohm]
  L: 0.4          # coil inductance [H]
f:
  - v
  - g0 - k*i**2/(m*x**2)
  - -R*i/L
g: [0, 0, 1/L]
h: [x]
operating_point: {x: 0.008, v: 0, i: '0.008*sqrt(0.05*9.81/5.0e-5)'}
design:
  # sample_time, reference_model and input_limits are chosen here; tdc and tdo were written by iol-gen tune
  # (iol-gen tune plants/maglev.yaml --free tdc --free tdo --write OUT.yaml reproduces them)
  sample_time: 5.0e-4         # 2 kHz
  reference_model:
    poles: [-30, -30, -30]
  tdc:
    b_hat: -492
    delay: 0.001
  tdo:
    poles: [-300, -300, -300]
    alpha: 0.8
    delay: 0.0005
  input_limits: [0, 24]       # the amplifier drives the coil one way [V]
simulation:
  duration: 0.5
  reference: {kind: step, value: 0.009}  # 1 mm further from the magnet
  noise: {kind: uniform, amplitude: 1.0e-5, seed: 0}   # the gap sensor: +-10 um
