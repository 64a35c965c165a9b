experiment:
  env_id: SPMTCartPole-v0
  agent:
    training_targets:
    - - -1.0
    - - -0.5
    - - 0.0
    - - 0.5
    - - 1.0
    target_cov:
    - - 0.0
      - 0.0
      - 0.0
      - 0.0
    - - 0.0
      - 0.0
      - 0.0
      - 0.0
    - - 0.0
      - 0.0
      - 0.0
      - 0.0
    - - 0.0
      - 0.0
      - 0.0
      - 0.0
    policy: rbf
    squash: sin
    policy_increment: null
    num_basis: 100
    horizon: null
    seed: 0
    policy_iters: 150
    policy_stall_rtol: null
    policy_stall_iters: 10
    policy_restarts: 1
    restart_noise: 0.1
    restart_trials: null
    beam_size: 1
    beam_trials: 0
    gp_iters: 100
    target_selection: utility
    target_curriculum: 0
    target_proposal: null
    approach_offset: null
    approach_steps: 0
    proposal_candidates: 13
    max_training_targets: 8
    proposal_start_cost: 0.3
    proposal_margin: 0.05
    sparse_threshold: 300
    num_inducing: 300
    random_rollouts: 1
    search_workers: 1
    threads: 1
    compile: true
    extra: {}
  trials: 10
  independent: true
  env_kwargs: {}
  description: 'Experiment 3: five independent single-target controllers, 10 trials
    each'
  covered: 1.2
seed: 9
rollouts: null
generalisation: true
generalisation_rollouts: 100
progress: false
