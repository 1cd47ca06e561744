name: coupled_tanks
description: >
  Two interacting tanks side by side (the textbook two-tank process, e.g. Astrom and Hagglund, Advanced PID
  Control, 2006; Seborg et al., Process Dynamics and Control): a pump fills tank 1, a pipe at the floor
  connects it to tank 2, which drains through an orifice. Torricelli flows: through the pipe
  a12 sqrt(2 g |h1 - h2|), in the direction of the higher level (it reverses when h2 > h1), out of tank 2
  a2 sqrt(2 g h2). States: the levels h1, h2 [m] from the tanks' floor. Input: the pump's flow [mL/s].
  Output: the level of tank 2, 0.15 m at the operating point (not 0), where h1 - h2 = (a2/a12)^2 h2
  and the pump delivers the outflow a2 sqrt(2 g h2) = 85.8 mL/s. Relative degree 2 = n, b = a12 sqrt(2 g)
  / (2 A1 A2 sqrt(|h1 - h2|)) / 1e6: singular where the levels are equal.
states: [h1, h2]
inputs: [u]
outputs: [level]
parameters:
  A1: 0.0154      # cross-section of tank 1 [m^2] (14 cm diameter)
  A2: 0.0154      # of tank 2 [m^2]
  a12: 7.0e-5     # the connecting pipe's effective area [m^2]
  a2: 5.0e-5      # tank 2's outlet [m^2]
  g0: 9.81        # gravity [m/s^2]
f:
  - -a12*sign(h1 - h2)*sqrt(2*g0*abs(h1 - h2))/A1
  - (a12*sign(h1 - h2)*sqrt(2*g0*abs(h1 - h2)) - a2*sqrt(2*g0*h2))/A2
g: [1/(1e6*A1), 0]
h: [h2]
operating_point: {h1: 0.15*(1 + (5/7)**2), h2: 0.15}
design:
  # sample_time, reference_model and input_limits are chosen here; tdc and tdo were written by iol-gen tune
  # (iol-gen tune plants/coupled_tanks.yaml --free tdc --free tdo --write OUT.yaml reproduces them)
  sample_time: 0.2
  reference_model:
    poles: [-0.04, -0.05]
  tdc:
    b_hat: 1.99e-05
    delay: 0.2
  tdo:
    poles: [-1.24, -1.24]
    alpha: 0.1
    delay: 0.4
  input_limits: [0, 250]      # the pump [mL/s]
simulation:
  duration: 300
  reference: {kind: step, value: 0.2, time: 5}   # at rest at 0.15 m for 5 s, then 5 cm up
  noise: {kind: uniform, amplitude: 0.0002, seed: 0}   # the level sensor: +-0.2 mm
