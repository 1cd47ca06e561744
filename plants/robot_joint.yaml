name: robot_joint
description: >
  One revolute joint of a robot arm carrying a link against gravity, driven by a torque (a current-
  controlled motor through a gear, reflected to the joint), the rigid single-link model of Spong,
  Hutchinson and Vidyasagar, Robot Modeling and Control (2006), with viscous friction and Coulomb
  friction smoothed by tanh (the static part of the friction models surveyed by Olsson et al., European
  J. Control 4, 1998): J q'' = tau - m g lc sin(q) - bv w - tau_c tanh(w / w_s). States: joint angle q
  [rad] from hanging down, joint speed w [rad/s]. Input: joint torque [N m]. Output: the angle, pi/4 at
  the operating point (not 0), where the motor holds m g lc sin(pi/4) = 2.08 N m. Relative degree
  2 = n, b = 1/J.
states: [q, w]
inputs: [tau]
outputs: [angle]
parameters:
  J: 0.05         # link and reflected rotor inertia about the joint [kg m^2]
  m: 1.2          # link mass [kg]
  lc: 0.25        # joint to the link's centre of mass [m]
  g0: 9.81        # gravity [m/s^2]
  bv: 0.02        # viscous friction [N m s/rad]
  tau_c: 0.3      # Coulomb friction [N m]
  w_s: 0.01       # speed over which the Coulomb friction turns round [rad/s]
f:
  - w
  - (-m*g0*lc*sin(q) - bv*w - tau_c*tanh(w/w_s))/J
g: [0, 1/J]
h: [q]
operating_point: {q: pi/4, w: 0}
design:
  # sample_time, reference_model and input_limits are chosen here; tdc and tdo were written by iol-gen tune
  # (iol-gen tune plants/robot_joint.yaml --free tdc --free tdo --write OUT.yaml reproduces them)
  sample_time: 0.001
  reference_model:
    poles: [-10, -10]
  tdc:
    b_hat: 38.9
    delay: 0.001
  tdo:
    poles: [-500, -500]
    alpha: 0.2
    delay: 0.004
  input_limits: [-10, 10]     # the motor's peak torque at the joint [N m]
simulation:
  duration: 1.5
  reference: {kind: step, value: pi/3}
  plant:
    quantization: '2*pi/16384'    # a 4096-line encoder, read in quadrature
