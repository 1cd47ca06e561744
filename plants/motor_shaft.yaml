name: motor_shaft
description: >
  A DC motor driving a load through a flexible shaft, measured by the motor's encoder: the two-inertia
  drive of motion-control textbooks (e.g. Ellis, Control System Design Guide, the resonant load), with
  the armature circuit of the voltage-driven DC motor (Franklin, Powell and Emami-Naeini, Feedback
  Control of Dynamic Systems). Jm th_m'' = Kt i - k (th_m - th_l) - c (w_m - w_l) - bm w_m,
  Jl th_l'' = k (th_m - th_l) + c (w_m - w_l), L i' = u - R i - Kt w_m. States: motor and load angles
  [rad] and speeds [rad/s], armature current [A]. Input: armature voltage [V]. Output: the motor angle.
  Linear; relative degree 3, b = Kt / (Jm L) = 2.5e6; the zero dynamics are the load swinging on the
  shaft (-5 +- 316j rad/s): lightly damped, so the loop around the plant itself (check 3), not the
  chain y''' = b u, decides how large b_hat may be (3.6e7 here, where the chain allows 8.9e7).
states: [th_m, w_m, th_l, w_l, i]
inputs: [u]
outputs: [angle]
parameters:
  Jm: 2.0e-5      # rotor inertia [kg m^2] (200 g cm^2)
  Jl: 1.0e-4      # load inertia [kg m^2], five times the rotor's
  k: 10.0         # shaft stiffness [N m/rad]
  c: 1.0e-3       # shaft damping [N m s/rad]
  bm: 1.0e-5      # bearing friction [N m s/rad]
  Kt: 0.05        # torque and back-EMF constant [N m/A = V s/rad]
  R: 1.0          # armature resistance [ohm]
  L: 1.0e-3       # armature inductance [H]
f:
  - w_m
  - (Kt*i - k*(th_m - th_l) - c*(w_m - w_l) - bm*w_m)/Jm
  - w_l
  - (k*(th_m - th_l) + c*(w_m - w_l))/Jl
  - (-R*i - Kt*w_m)/L
g: [0, 0, 0, 0, 1/L]
h: [th_m]
design:
  # sample_time, reference_model and input_limits are chosen here; tdc and tdo were written by iol-gen tune
  # (iol-gen tune plants/motor_shaft.yaml --free tdc --free tdo --write OUT.yaml reproduces them)
  sample_time: 1.0e-4         # 10 kHz
  reference_model:
    poles: [-100, -100, -100]
  tdc:
    b_hat: 3100000
    delay: 0.0001
  tdo:
    poles: [-5000, -5000, -5000]
    alpha: 0.95
    delay: 0.0004
  input_limits: [-24, 24]     # the amplifier [V]
simulation:
  duration: 0.3
  reference: {kind: step, value: 1.0}    # one radian
