name: cart_pole
description: >
  Cart with an inverted point-mass pendulum, output the cart position (the balance system of
  Astrom and Murray, Feedback Systems, 2008, Example 2.1 / Sec. 3.1, with J = 0 and no friction).
  p, v: cart position and velocity; th, om: pendulum angle (upright = 0) and rate; u: force.
  Relative degree 2 with b = 1/(M + m sin(th)^2); the zero dynamics are the pendulum held by a
  fixed cart, th'' = (grav/l) sin(th): linearized eigenvalues +-sqrt(grav/l), the right-half-plane
  zero of the linearized transfer function F -> p (Astrom and Murray: +-sqrt(m g l / J_t)):
  non-minimum phase.
states: [p, th, v, om]
inputs: [u]
outputs: [y]
parameters: {M: 1.0, m: 0.1, l: 0.5, grav: 9.81}
f:
  - v
  - om
  - (m*grav*sin(th)*cos(th) - m*l*om**2*sin(th))/(M + m*sin(th)**2)
  - grav/l*sin(th) + cos(th)/l*(m*grav*sin(th)*cos(th) - m*l*om**2*sin(th))/(M + m*sin(th)**2)
g: [0, 0, 1/(M + m*sin(th)**2), cos(th)/(l*(M + m*sin(th)**2))]
h: [p]
