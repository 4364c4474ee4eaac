# The decision problem for disturbed and frictionless plates (docs/results/design.md gives
# the measurements behind each choice; the previous design is task=robust_v1):
# - states: the sign of the sliding variable sigma = e + 0.2 s * v times 5 bins of |sigma|
#   (edges 2 / 5 / 10 / 20 mm): 10 states per axis;
# - actions: 2, tilting toward - or +; the decoder sizes the tilt by the continuous sigma,
#   min(12 rad/m * |sigma|, 0.1 rad) (decoder=proportional: the graded decoder with bins of
#   zero width; the network picks the direction);
# - a decision every control step (hold 1);
# - the state is the observer's predicted to when its command takes effect (a Smith
#   predictor over the command delay and the servo lag);
# - reward: potential-based, F = gamma * Phi(s') - Phi(s), Phi = -|e + 0.3 s * v| / 2 mm of
#   the state predicted 2 control periods further (the newest command held), so that a
#   decision's own command reaches its reward; |F| <= 1, -5 when the ball leaves the plate
#   (no state->action table, no teacher);
# - a protective reflex, fixed and not learned: while the ball's stopping point
#   p + v|v| / (2 * 0.35 m/s^2) lies beyond 70 mm of the centre, the axis tilts 0.1 rad
#   toward it instead of by its network; overridden decisions are counted (the trajectory's
#   reflex_x/y, metrics.json's reflex_overrides) and not credited.
defaults:
  - /schema/task/plate@_here_
  - _self_
encoder: sliding
sliding_lambda_s: 0.2
sliding_edges_m: [0.002, 0.005, 0.01, 0.02]
decoder: proportional
tilt_gains_rad_m: [12.0]
tilt_limit_rad: 0.1
reward: potential
potential_lambda_s: 0.3
potential_scale_m: 0.002
potential_clip: 1.0
penalty_fail: 5.0
predict_delay: true
potential_lead_steps: 2
hold_steps: 1
reflex_edge_m: 0.07
reflex_decel_m_s2: 0.35
reflex_tilt_rad: 0.1
