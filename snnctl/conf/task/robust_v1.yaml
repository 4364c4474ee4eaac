# The first decision problem for disturbed and frictionless plates: task=robust until the
# design of docs/results/design.md replaced it (kept so that its runs, trajectories and
# results stay reproducible):
# - states: the sign of the sliding variable sigma = e + 0.3 s * v times 5 bins of |sigma|
#   (edges 2 / 5 / 10 / 20 mm): 10 states per axis, velocity-aware;
# - actions: 2, tilting toward - or +, graded by the |sigma| bin (5 / 15 / 30 / 50 / 80 mrad);
# - the state (and reward) of a decision is the observer's predicted to when its command
#   takes effect (a Smith predictor over the command delay and the servo lag);
# - reward: potential-based, F = gamma * Phi(s') - Phi(s), Phi = -|e + 0.3 s * v| / 2 mm,
#   |F| <= 1, -5 when the ball leaves the plate (no state->action table, no teacher);
# - a decision holds its action for 3 control steps (semi-MDP credit).
# Its ceiling (the best fixed table, benchmarks/design_ceiling.py) is 3.2-3.9 mm on the
# turbulent plate: the design, not the learner, caps it there.
defaults:
  - /schema/task/plate@_here_
  - _self_
encoder: sliding
sliding_lambda_s: 0.3
sliding_edges_m: [0.002, 0.005, 0.01, 0.02]
decoder: graded
tilt_bins_rad: [0.005, 0.015, 0.03, 0.05, 0.08]
reward: potential
potential_lambda_s: 0.3
potential_scale_m: 0.002
potential_clip: 1.0
penalty_fail: 5.0
predict_delay: true
hold_steps: 3
