name: unicycle
description: >
  The kinematic unicycle (a wheeled robot that rolls without slipping: Siciliano, Sciavicco, Villani and
  Oriolo, Robotics: Modelling, Planning and Control, 2009, Sec. 11.2): x' = v cos theta, y' = v sin theta,
  theta' = omega. States: the position x, y [m] and the heading theta [rad]. Inputs: the forward speed v
  [m/s] and the turning rate omega [rad/s]. Outputs: the position. Each output has relative degree 1, but the
  decoupling matrix [[cos theta, 0], [sin theta, 0]] is singular everywhere (omega moves neither x nor y
  at once; the speed can only push along the heading), so input-output linearization does not apply:
  iol-gen analyze reports it as not well defined and iol-gen generate refuses it. A controller for this
  robot needs another output (a point ahead of the axle) or dynamic extension.
states: [x, y, theta]
inputs: [v, omega]
outputs: [px, py]
f: [0, 0, 0]
g:
  v: [cos(theta), sin(theta), 0]
  omega: [0, 0, 1]
h: [x, y]
operating_point: {x: 0, y: 0, theta: 0}
design:
  # what a user would try; generation stops at the singular decoupling matrix before these are used
  sample_time: 0.01
  reference_model:
    poles: [-1]
  tdc:
    b_hat: [1, 1]
    delay: 0.01
  tdo:
    poles: [-20]
    alpha: 0.5
    delay: 0.02
  input_limits: [[-1, 1], [-2, 2]]    # [m/s], [rad/s]
simulation:
  duration: 5
  reference: {kind: step, value: [1.0, 0.5]}
