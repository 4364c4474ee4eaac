# The BDM-SNN for CartPole (+experiment=cartpole): the same network and rule, with the
# learning constants measured for a failure signal that comes only at the end of an episode
# (README, "CartPole-v1"): an eligibility that carries about 0.8 of itself from one decision
# to the next (tau 50 network steps, about 10 steps a decision: the tabular actor-critic's
# trace of 1983 is 0.9 per step), a learning rate that keeps a failure's step small against
# the weight range, less exploration noise (a choice is a race between one bounded pathway
# per action: noise comparable to the weights' effect erases what they learned), a larger
# critic rate (the TD errors of a failure-only signal are small) and a critic horizon of 20
# steps. `python benchmarks/cartpole_ase.py` shows the same dependencies in the tabular form.
defaults:
  - /schema/controller/bdm_snn@_here_
  - _self_
name: bdm_snn
td_discount: 0.95
learning_rate: 0.25
baseline_rate: 0.2
tau_elig_steps: 50.0
explore_std: 0.15
