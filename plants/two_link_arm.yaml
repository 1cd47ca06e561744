name: two_link_arm
description: >
  A planar two-link arm moving in a vertical plane (the planar elbow manipulator of Spong, Hutchinson and
  Vidyasagar, Robot Modeling and Control, 2006, Sec. 7.4), each joint driven by a torque, with viscous
  friction at both joints: M(q) q'' + C(q, q') q' + G(q) + F q' = tau. Angles as in the book: q1 of link 1
  from the horizontal, q2 of link 2 relative to link 1, both counter-clockwise, gravity along -y. With
  D11 = m1 lc1^2 + m2 (l1^2 + lc2^2 + 2 l1 lc2 cos q2) + I1 + I2, D12 = m2 (lc2^2 + l1 lc2 cos q2) + I2,
  D22 = m2 lc2^2 + I2 and h = -m2 l1 lc2 sin q2: C q' = (h (2 q1' q2' + q2'^2), -h q1'^2), G = ((m1 lc1 +
  m2 l1) g cos q1 + m2 lc2 g cos(q1 + q2), m2 lc2 g cos(q1 + q2)). Below, q'' = M^-1 (tau - C q' - G - F q')
  is written out with M^-1 = [[D22, -D12], [-D12, D11]] / (D11 D22 - D12^2), so the g columns are the
  columns of M(q)^-1. States: joint angles q1, q2 [rad], joint speeds dq1, dq2 [rad/s]. Inputs: joint
  torques [N m]. Outputs: the joint angles. Relative degree (2, 2) = n, decoupling matrix M(q)^-1 (never
  singular: D11 D22 - D12^2 > 0). At the operating point link 1 is horizontal and link 2 points straight
  up; the shoulder holds (m1 lc1 + m2 l1) g = 6.01 N m there.
states: [q1, q2, dq1, dq2]
inputs: [tau1, tau2]
outputs: [angle1, angle2]
parameters:
  # links: uniform aluminium bars, centre of mass at the middle, I = m l^2 / 12 about it
  m1: 1.5         # link 1 mass [kg]
  l1: 0.35        # link 1 length, shoulder to elbow [m]
  lc1: 0.175      # shoulder to link 1's centre of mass [m]
  I1: 0.0153125   # link 1 inertia about its centre of mass, 1.5 * 0.35^2 / 12 [kg m^2]
  m2: 1.0         # link 2 mass [kg] (link 2 is 0.30 m long)
  lc2: 0.15       # elbow to link 2's centre of mass [m]
  I2: 0.0075      # link 2 inertia about its centre of mass, 1.0 * 0.30^2 / 12 [kg m^2]
  g0: 9.81        # gravity [m/s^2]
  b1: 0.08        # viscous friction of the shoulder [N m s/rad]
  b2: 0.05        # viscous friction of the elbow [N m s/rad]
f:
  - dq1
  - dq2
  - (-(m2*lc2**2 + I2)*(-m2*l1*lc2*sin(q2)*(2*dq1*dq2 + dq2**2) + (m1*lc1 + m2*l1)*g0*cos(q1) + m2*lc2*g0*cos(q1 + q2) + b1*dq1)
     + (m2*(lc2**2 + l1*lc2*cos(q2)) + I2)*(m2*l1*lc2*sin(q2)*dq1**2 + m2*lc2*g0*cos(q1 + q2) + b2*dq2))
    / ((m1*lc1**2 + m2*(l1**2 + lc2**2 + 2*l1*lc2*cos(q2)) + I1 + I2)*(m2*lc2**2 + I2) - (m2*(lc2**2 + l1*lc2*cos(q2)) + I2)**2)
  - ((m2*(lc2**2 + l1*lc2*cos(q2)) + I2)*(-m2*l1*lc2*sin(q2)*(2*dq1*dq2 + dq2**2) + (m1*lc1 + m2*l1)*g0*cos(q1) + m2*lc2*g0*cos(q1 + q2) + b1*dq1)
     - (m1*lc1**2 + m2*(l1**2 + lc2**2 + 2*l1*lc2*cos(q2)) + I1 + I2)*(m2*l1*lc2*sin(q2)*dq1**2 + m2*lc2*g0*cos(q1 + q2) + b2*dq2))
    / ((m1*lc1**2 + m2*(l1**2 + lc2**2 + 2*l1*lc2*cos(q2)) + I1 + I2)*(m2*lc2**2 + I2) - (m2*(lc2**2 + l1*lc2*cos(q2)) + I2)**2)
g:
  tau1:
    - 0
    - 0
    - (m2*lc2**2 + I2)
      / ((m1*lc1**2 + m2*(l1**2 + lc2**2 + 2*l1*lc2*cos(q2)) + I1 + I2)*(m2*lc2**2 + I2) - (m2*(lc2**2 + l1*lc2*cos(q2)) + I2)**2)
    - -(m2*(lc2**2 + l1*lc2*cos(q2)) + I2)
      / ((m1*lc1**2 + m2*(l1**2 + lc2**2 + 2*l1*lc2*cos(q2)) + I1 + I2)*(m2*lc2**2 + I2) - (m2*(lc2**2 + l1*lc2*cos(q2)) + I2)**2)
  tau2:
    - 0
    - 0
    - -(m2*(lc2**2 + l1*lc2*cos(q2)) + I2)
      / ((m1*lc1**2 + m2*(l1**2 + lc2**2 + 2*l1*lc2*cos(q2)) + I1 + I2)*(m2*lc2**2 + I2) - (m2*(lc2**2 + l1*lc2*cos(q2)) + I2)**2)
    - (m1*lc1**2 + m2*(l1**2 + lc2**2 + 2*l1*lc2*cos(q2)) + I1 + I2)
      / ((m1*lc1**2 + m2*(l1**2 + lc2**2 + 2*l1*lc2*cos(q2)) + I1 + I2)*(m2*lc2**2 + I2) - (m2*(lc2**2 + l1*lc2*cos(q2)) + I2)**2)
h: [q1, q2]
operating_point: {q1: 0, q2: pi/2, dq1: 0, dq2: 0}
design:
  sample_time: 0.001
  reference_model:             # each joint: a critically damped second order, 0.3 s to 80 %
    poles: [-10, -10]
  tdc:
    b_hat: [[5.44, -5.44], [-5.44, 38.8]]   # M(q0)^-1 at the operating point (q2 = pi/2), rounded
    delay: 0.001
  tdo:
    poles: [-400, -400]
    alpha: 0.5
    delay: 0.005
  input_limits: [[-25, 25], [-10, 10]]   # the joint motors' peak torques [N m]
  check_region: {q1: [-0.5, 1.0], q2: [0.5, 2.5], dq1: [-3, 3], dq2: [-3, 3]}
simulation:
  duration: 2.0
  # from rest at the operating point the shoulder steps 0.5 rad up at 0.2 s, the elbow 0.57 rad down at 1 s
  reference: {kind: step, value: [0.5, 1.0], time: [0.2, 1.0]}
  plant:
    # a 0.5 kg point mass at the tip of link 2 (0.30 m from the elbow), not in the design model:
    # m2 = 1.0 + 0.5, lc2 = (1.0 * 0.15 + 0.5 * 0.30) / 1.5 = 0.2,
    # I2 = 0.0075 + 1.0 * (0.2 - 0.15)^2 + 0.5 * (0.30 - 0.2)^2 = 0.015 (parallel axes)
    parameters: {m2: 1.5, lc2: 0.2, I2: 0.015}
