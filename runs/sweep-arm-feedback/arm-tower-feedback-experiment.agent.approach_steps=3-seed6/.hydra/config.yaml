experiment:
  env_id: SPMTLynxArm-v0
  agent:
    training_targets:
    - - 0.15
      - -0.06
      - 0.0645
    - - 0.15
      - -0.06
      - 0.1505
    - - 0.15
      - -0.06
      - 0.19349999999999998
    target_cov:
    - - 0.00046224999999999993
      - 0.0
      - 0.0
      - 0.0
      - 0.0
      - 0.0
      - 0.0
    - - 0.0
      - 0.00046224999999999993
      - 0.0
      - 0.0
      - 0.0
      - 0.0
      - 0.0
    - - 0.0
      - 0.0
      - 0.00046224999999999993
      - 0.0
      - 0.0
      - 0.0
      - 0.0
    - - 0.0
      - 0.0
      - 0.0
      - 0.0
      - 0.0
      - 0.0
      - 0.0
    - - 0.0
      - 0.0
      - 0.0
      - 0.0
      - 0.0
      - 0.0
      - 0.0
    - - 0.0
      - 0.0
      - 0.0
      - 0.0
      - 0.0
      - 0.0
      - 0.0
    - - 0.0
      - 0.0
      - 0.0
      - 0.0
      - 0.0
      - 0.0
      - 0.0
    policy: feedback
    squash: sin
    policy_increment: 1.0
    num_basis: 100
    horizon: null
    seed: 0
    policy_iters: 150
    policy_stall_rtol: null
    policy_stall_iters: 10
    policy_restarts: 0
    restart_noise: 0.1
    restart_trials: null
    beam_size: 1
    beam_trials: 0
    gp_iters: 100
    target_selection: utility
    target_curriculum: 0
    target_proposal: null
    approach_offset:
    - 0.0
    - 0.0
    - 0.03
    approach_steps: 3
    proposal_candidates: 13
    max_training_targets: 8
    sparse_threshold: 300
    num_inducing: 300
    random_rollouts: 5
    search_workers: 1
    threads: 1
    compile: false
    extra: {}
  trials: 16
  independent: false
  env_kwargs:
    release_height: 0.008
    observe_command: true
    level_weight: 0.043
  description: 'tower building: arm-tower with the feedback policy, an integral controller
    on the cost''s residual that rests exactly at every target'
  covered: 1.2
seed: 6
rollouts: null
generalisation: true
generalisation_rollouts: 100
progress: false
