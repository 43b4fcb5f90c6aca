# ncactl experiments: the thesis "Critically Pre-Trained Neural Cellular Automata as Robot
# Controllers", docs/method.md section 7. Resolution: defaults <- experiment overrides <- variant
# <- scale (its per_env block last). Every key is validated (ncactl/specs.py documents each).
# "paper:" marks a value the thesis fixes; "ours:" a value we chose, with the reason.

defaults:
  seeds: 10                      # paper: ten seeds per experiment
  env: {id: CartPole-v1, max_steps: 2000}   # paper: validation up to 2000 steps
  nca:
    height: 8                    # ours: docs/feasibility.md: 8x8 beat 12x12 at equal N (inputs nearer outputs)
    width: 8
    channels: 12                 # ours: as the feasibility prototype (11 information + 1 output)
    perception: learned          # Variengien: learned 3x3 conv
    perception_width: 32
    hidden_width: 32
    pre_process_width: 16
    attention_reduction: 2
    fire_rate: 0.5               # Variengien / paper
    steps: 24                    # ours: docs/feasibility.md: N=24 learned best of 10/16/24 (~0.5 cells per step at rate 0.5)
    bound: 5.0                   # Variengien: overflow beyond +-5
    bound_weight: 100.0          # Variengien: weight 100
    q_scale: 1.0                 # ours: under ddqn.reward failure Q lies in [-1, 0], so the last channel holds Q itself, inside the bound 5
                                 # (50 held the +1-per-step reward's Q <= 100 at gamma 0.99; LunarLander keeps 50, below)
  pretrain:
    steps: 3000                  # ours: implicit task loss 0.046 after 1000 steps, 0.002 after 3000 (measured, seed 0)
    batch: 32
    pool_size: 256
    fresh_per_batch: 4
    lr: 1.0e-3
    explicit_fit: anchored       # ours: C(r) = exp(-r/xi) through C(0) = 1; a free amplitude let the NCA game the fit (xi 1000)
  ddqn:
    steps: 3500                  # paper: 3500 optimisation steps (x3 on LunarLander)
    tau: 0.1                     # paper: Polyak 0.1
    lr: 1.0e-3                   # paper: AdamW 1e-3, no annealing
    env_steps: 2                 # paper and Variengien: K = 2
    early_memory: 1000           # paper: first 1000 transitions
    early_fraction: 0.25         # ours: share of each batch from the early memory
    gamma: 0.99                  # ours (the thesis is silent): mlp control, 3 seeds, 3500 steps: curve mean 273 vs 228 at 0.95 (batch 32), 533 vs 273 with batch 128; at 0.95 Q saturates at 20 and the action gap is 2-3% of Q (docs/learning-audit.md)
    batch: 32                    # ours, for the NCA in the persistent regime: seeds 0-2 at full, curve mean 142.4 at batch 32 vs 165.9 at 128
                                 # (inside the seeds' spread) at a quarter of the cost (1211 s vs 4458 s, seed 0); the mlp keeps 128 (its variant)
    lattices: 2                  # ours: lattice configurations per transition (folded into the batch)
    eps_steps: 1500              # ours: linear 1 -> 0.05 over 1500 steps
    validate_every: 50
    validate_episodes: 3         # ours: one episode jumps by +-100 (docs/feasibility.md)
    reward: failure              # ours (the thesis says only "Cart-Pole-v2"): -1 on failure, 0 otherwise; mlp control, seeds 0-9, gamma 0.99,
                                 # batch 128, tau 0.1: curve mean 758 (every seed's max 2000) vs 345 with the environment's +1 per step, which
                                 # makes Q climb to ~100 by bootstrapping with an action gap ~1% of it (docs/training-loop.md)
    next_lattice: after          # ours: s' on the lattice after processing s (the recurrent backup), the persistent regime's pair
    lattice_regime: persistent   # ours: each environment slot keeps its lattice through the episode, as validation acts (docs/method.md
                                 # section 4): new + implicit, seeds 0-2 at full and batch 128: curve mean 165.9 vs 49.0 in the method's
                                 # acting regime (seeds 0-1), paired by seed and pre-training; the acting regime stays a named option
  es:
    generations: 50              # paper: 50 generations (x3 on LunarLander)
    mu: 20                       # ours: docs/feasibility.md: mu 20 / sigma 0.2 moved, mu 10 / sigma 0.05 did not
    sigma0: 0.2
    p0: 0.05                     # paper
    tensor_fraction: 0.1         # paper: 10% of the tensors
    rule: lognormal              # docs/method.md: the paper's literal rule pushes p to 1 at once

variants:
  # architectures (Tables I-II); parameter counts are matched by widening the core
  new: {nca: {pre_process: true, post_process: true}}
  old: {nca: {pre_process: false, post_process: false}}
  new-no-pre-process: {nca: {pre_process: false, post_process: true}}
  new-no-post-process: {nca: {pre_process: true, post_process: false}}
  # ours: the loop's control row, "what the loop can do" (not in the thesis): a 4-64-64-2 MLP (4,610 parameters
  # on CartPole) in place of the NCA, trained by the same train_ddqn, replay, targets, epsilon and validation
  # its loop: batch 128 (mlp control, 3 seeds, gamma 0.99: curve mean 533 vs 273 at 32 vs 423 at 256); the lattice regime is
  # moot without a lattice and pinned to the acting values its stored runs were trained with
  mlp: &mlp {nca: {network: mlp}, pretrain: {method: none}, ddqn: &acting_loop {lattice_regime: acting, next_lattice: same, batch: 128}}
  # pre-training methods (Tables III-IV)
  standard: {pretrain: {method: standard}}
  implicit: &implicit {pretrain: {method: implicit}}
  explicit: {pretrain: {method: explicit}}
  # ours: explicit-target (C(r) matched to exp(-r / xi*), xi* = 0.35 L) with the implicit task at weight 1, started
  # from the seed's implicit pre-training (3000 steps, shared with the implicit variant) for 1000 more steps. Seed 0
  # (scratch): passes all four criteria (xi 1.98, decay 0.54, variance 0.20, reach 0.80); from a fresh NCA the same
  # loss reached xi 3.8 / 2.0 but left the outputs blind (reach 0.0075 / 0.0062 at task weight 1 / 5). docs/method.md
  explicit-target: {pretrain: &explicit_target {method: explicit-target, start: implicit, steps: 1000, explicit_task_weight: 1.0}}
  # ours: more NCA steps per environment step for a larger lattice (lunarlander-large-sweep): at fire rate 0.5 a signal
  # crosses ~0.5 cells per step, and 12 x 12 puts the outputs further from the inputs than 10 x 10
  ddqn-explicit-target-steps32: {control: ddqn, pretrain: *explicit_target, nca: {steps: 32}}
  # ours: lunarlander's ddqn-explicit-target row inside lunarlander-large (one training key: lunarlander's lattice, its
  # one pre-training attempt and its ES generations, which the run id hashes), copied, so the row costs no compute
  ddqn-explicit-target-10x10: {control: ddqn, pretrain: {<<: *explicit_target, attempts: 1}, nca: {height: 10, width: 10}, es: {generations: 150}}
  # ours: the mlp at 3x LunarLander's DDQN steps (lunarlander-large-sweep): whether the loop's budget, not the lattice,
  # is what holds LunarLander below 200. Scratch, seed 0 at 10500 steps: curve mean -193, best validation 231, with its
  # four validations above 200, all after step 10000 (AMD EPYC, CODE_VERSION 0.4.0)
  mlp-steps31500: {<<: *mlp, ddqn: {<<: *acting_loop, steps: 31500}}
  # control training (Table V, LunarLander)
  ddqn: {control: ddqn}
  es:
    control: es
    # ours: episodes per fitness evaluation. Set here, not in the defaults, so DDQN specs (and run ids) keep
    # the ESSpec default. Measured from standard pre-training (seed 0, 50 generations): best fitness 71 / 114 / 124
    # with 2 / 4 / 8 episodes, population mean 39 / 59 / 78; the best individual of the 2-episode run flipped the
    # sign of its response to the pole angle from one fresh lattice to the next, and 2 episodes could not see it.
    es: &es_fitness {episodes: 4}
    ddqn: *acting_loop             # unused by an ES run; pinned to the values its stored runs were hashed with (the run id hashes the whole spec)
  ddqn-explicit-target: {control: ddqn, pretrain: *explicit_target}   # ours: Table V's DDQN from a start that passes
  # ours: Table V's ES from it, mutation sigma0 0.05. Seeds 0-2 (CODE_VERSION 0.4.0, 50 generations): best fitness
  # 353 / 39 / 23 at sigma0 0.05 against 66 / 56 / 55 at 0.2 (81 at 0.02, seed 0): one seed climbs, the others do not,
  # so the difference is not measured; 0.05 is kept for the seed that learns (docs/method.md section 5)
  es-explicit-target: {control: es, es: {episodes: 4, sigma0: 0.05}, pretrain: *explicit_target, ddqn: *acting_loop}   # ddqn: as es
  # ours, a screen in `sensitivity`: the same ES with Appendix B's update as printed (p_j + exp(.), so a chosen tensor soon
  # has every entry mutated: a far stronger mutation than the log-normal rule's 5% of the entries; docs/method.md section 5)
  es-explicit-target-literal: {control: es, es: {episodes: 4, sigma0: 0.05, rule: literal}, pretrain: *explicit_target}

  # the sensitivity experiment (ours): each variant changes one open setting of the loop from the defaults,
  # on the mlp control or on the new architecture after implicit pre-training
  mlp-reward-env: {<<: *mlp, ddqn: {reward: env}}         # the environment's +1 per step (CODE_VERSION 0.2.0)
  mlp-gamma0.95: {<<: *mlp, ddqn: {gamma: 0.95}}
  mlp-gamma0.995: {<<: *mlp, ddqn: {gamma: 0.995}}
  mlp-batch32: {<<: *mlp, ddqn: {batch: 32}}
  mlp-batch256: {<<: *mlp, ddqn: {batch: 256, lattice_pool: 1024}}   # the pool must hold batch x lattices
  mlp-tau0.01: {<<: *mlp, ddqn: {tau: 0.01}}            # tau is paper-fixed (0.1): here only as a measured sensitivity
  mlp-learning-starts1000: {<<: *mlp, ddqn: {learning_starts: 1000}}
  mlp-eps750: {<<: *mlp, ddqn: {eps_steps: 750}}
  mlp-early-fraction0: {<<: *mlp, ddqn: {early_fraction: 0.0}}
  mlp-weight-decay0: {<<: *mlp, ddqn: {weight_decay: 0.0}}
  implicit-gamma0.95: {<<: *implicit, ddqn: {gamma: 0.95}}
  implicit-persistent: {<<: *implicit, ddqn: &persistent {lattice_regime: persistent, next_lattice: after}}
  # ours: what the persistent regime costs, two cheaper points (a full-scale persistent seed is ~70 min on one core):
  # a quarter of the batch, and half the NCA steps per environment step (the lattice now carries its state between them)
  implicit-persistent-batch32: {<<: *implicit, ddqn: {<<: *persistent, batch: 32}}
  implicit-persistent-steps12: {<<: *implicit, nca: {steps: 12}, ddqn: *persistent}
  # ours: the persistent regime's best weights balance the pole and lose the cart off the track (seeds 0-1: 10 greedy
  # episodes each, all ending with the cart off; seed 2 holds the cap); two cures of the drift (n-step needs next_lattice
  # same), screened at batch 32
  implicit-persistent-batch32-centred: {<<: *implicit, ddqn: {<<: *persistent, batch: 32, reward: failure-centred}}
  implicit-persistent-batch32-gamma0.995: {<<: *implicit, ddqn: {<<: *persistent, batch: 32, gamma: 0.995}}   # failures 200+ steps ahead felt
  # ours: its validation curve jumps between ~100 and 500-900 while its best weights hold 442-2000 steps (seed 0, 10 episodes):
  # the policy is found and lost again; two slower learners (lr and tau are paper-fixed: screens, not defaults at full)
  implicit-persistent-batch32-lr3e-4: {<<: *implicit, ddqn: {<<: *persistent, batch: 32, lr: 3.0e-4}}
  implicit-persistent-batch32-tau0.01: {<<: *implicit, ddqn: {<<: *persistent, batch: 32, tau: 0.01}}
  # ours: in the persistent regime a replayed transition's lattice was made by the weights of its time; the replay never
  # fills (7000 transitions at full) and a quarter of every batch comes from the first 1000 (the early memory), made by the
  # pre-trained weights. Replay without the early memory, and replay of the last 1000 transitions only
  implicit-persistent-batch32-early0: {<<: *implicit, ddqn: {<<: *persistent, batch: 32, early_fraction: 0.0}}
  implicit-persistent-batch32-recent: {<<: *implicit, ddqn: {<<: *persistent, batch: 32, early_fraction: 0.0, memory: 1000}}
  # ours: the whole history replayed, each stored lattice first refreshed by re-running the 8 observations before it through
  # today's weights (R2D2's burn-in, ncactl/burn_in.py): stale lattices answered without forgetting old transitions
  # Seed 0 (session 23): 141.7 in 2268 s, as the batch-32 reference (142.2): stale lattices are not the cause; recent seeds 0-2
  # 219.2 / 158.8 / 143.0 against 142.2 / 171.7 / 113.3 (docs/training-loop.md, session 23)
  implicit-persistent-batch32-burnin8: {<<: *implicit, ddqn: {<<: *persistent, batch: 32, burn_in: 8}}
  # ours: in the persistent regime lattices - 1 of each transition's lattices come from the pool, the latest acting lattices of
  # other episodes: Q(s, L) is learned on lattices whose history is not s's, which validation never shows. Only the stored lattice,
  # at half the rows (batch 32) and at the same rows (batch 64). Seeds 0-2: 150.5 / 53.7 / 94.8 (worse: the pool lattice stays);
  # batch 64 seed 0: 150.8
  implicit-persistent-batch32-lattices1: {<<: *implicit, ddqn: {<<: *persistent, batch: 32, lattices: 1}}
  implicit-persistent-batch64-lattices1: {<<: *implicit, ddqn: {<<: *persistent, batch: 64, lattices: 1}}
  # ours: the two NCA directions not screened by session 23: capacity (a wider cell, its own implicit pre-training) and
  # more lattice configurations per transition (the thesis's N = batch points this way; 4 rows per transition).
  # seed 0 (session 24, AMD EPYC): wide 175.5 (max 2000) in 1812 s, lattices4 147.5 (max 389) in 1315 s, both inside the
  # reference's 142.2 / 171.7 / 113.3: neither the cell's size nor the lattice samples limit the NCA (docs/training-loop.md)
  implicit-persistent-batch32-wide: {<<: *implicit, nca: {channels: 16, perception_width: 64, hidden_width: 64}, ddqn: {<<: *persistent, batch: 32}}
  implicit-persistent-batch32-lattices4: {<<: *implicit, ddqn: {<<: *persistent, batch: 32, lattices: 4}}
  # ours: the persistent regime from the explicit-target start, whose Q forgets the lattice it started on
  # (carried-lattice output std 0.0097 against 0.48 after implicit; docs/training-loop.md, session 20)
  explicit-target-persistent: {control: ddqn, pretrain: *explicit_target, ddqn: *persistent}
  explicit-target-persistent-batch32: {control: ddqn, pretrain: *explicit_target, ddqn: {<<: *persistent, batch: 32}}   # the cheaper batch
  # ours: advantage learning (alpha 0.9: action gap ~10x); the NCA did not resolve the failure reward's gap (0.5-1% of Q)
  # by MSE in distillation, and did once the loss was on the gap alone (docs/training-loop.md)
  mlp-advantage0.9: {<<: *mlp, ddqn: {advantage_learning: 0.9}}
  implicit-advantage0.9: {<<: *implicit, ddqn: {advantage_learning: 0.9}}
  # ours: Variengien's position reward under the failure reward (the mlp's curves fail by cart drift, beyond
  # gamma 0.99's horizon; docs/training-loop.md), alone and with the shorter horizon that widens the action gap
  mlp-reward-centred: {<<: *mlp, ddqn: {reward: failure-centred}}
  mlp-centred-gamma0.95: {<<: *mlp, ddqn: {reward: failure-centred, gamma: 0.95}}
  # ours: every action's Q trained per transition, each from its own simulated step (settable CartPole), the action
  # gap weighted 1e4 against the value: in distillation the NCA learned the teacher's policy only with the loss on the
  # gap (agreement 0.77-0.85 against 0.44-0.50 for MSE on Q; docs/training-loop.md)
  mlp-all-actions: {<<: *mlp, ddqn: {backup: all-actions, gap_weight: 1.0e+4}}
  # ours: n-step backups (ddqn.n_step, docs/method.md section 4) against the slow credit assignment of a cart drift
  mlp-n-step3: {<<: *mlp, ddqn: {n_step: 3}}
  mlp-n-step5: {<<: *mlp, ddqn: {n_step: 5}}

experiments:
  pretraining:
    table: "Figs. 13-14, 16"
    title: pre-training loss, correlation length and success test of each method (new architecture; explicit-target is ours)
    variants: [standard, implicit, explicit, explicit-target]
    overrides: {stage: pretrain, ddqn: *acting_loop}   # ddqn: unused by pre-training; pinned as the es variant's
  pretraining-lunarlander:
    table: "ours"
    title: the success test at the LunarLander lattice (10 x 10), implicit and explicit-target pre-training (new architecture; not in the thesis)
    variants: [implicit, explicit-target]
    overrides:
      stage: pretrain
      ddqn: {<<: *acting_loop, reward: env}   # unused by pre-training; pinned (and CartPole's failure reward would not validate here)
      env: {id: LunarLander-v3}
      nca: {height: 10, width: 10, q_scale: 50.0}   # the lunarlander experiment's lattice: its DDQN and ES runs start from these
  table1:
    table: "I"
    title: old vs new architecture (standard pre-training, DDQN, CartPole)
    variants: [old, new]
    overrides: {pretrain: {method: standard}, control: ddqn}
  table2:
    table: "II"
    title: ablation of the pre- and post-process (standard pre-training, DDQN, CartPole)
    variants: [new, new-no-pre-process, new-no-post-process, old]
    overrides: {pretrain: {method: standard}, control: ddqn}
  table3:
    table: "III"
    title: standard vs implicit pre-training (new architecture, DDQN, CartPole)
    variants: [standard, implicit, mlp]
    overrides: {control: ddqn}
  table4:
    table: "IV"
    title: explicit vs implicit pre-training (new architecture, DDQN, CartPole)
    # ours: explicit-target, the explicit objective that passes the success test; its runs are table5's
    # ddqn-explicit-target (one training key), copied, so the row costs no compute
    variants: [explicit, implicit, explicit-target]
    overrides: {control: ddqn}
  table5:
    table: "V"
    title: DDQN vs the (mu+lambda) evolution strategy (explicit pre-training, CartPole)
    variants: [ddqn, es, ddqn-explicit-target, es-explicit-target]
    overrides: {pretrain: {method: explicit}}
  es-start:
    table: "ours"
    title: the ES from each pre-training (new architecture, CartPole; not in the thesis, which starts ES from explicit only), and on the mlp control
    variants: [standard, implicit, explicit, mlp]   # ours: mlp = the ES's own ceiling, as table3's mlp row is the DDQN loop's
    overrides:
      seeds: 3                     # ours: a diagnostic beside Table V, not a thesis protocol
      control: es
      es: *es_fitness              # the es variant's fitness
      ddqn: *acting_loop           # unused by the ES; pinned as the es variant's
  sensitivity:
    table: "ours"
    title: the loop's open settings one at a time around the defaults (DDQN, CartPole; mlp control, new + implicit, new + explicit-target)
    variants: [mlp, mlp-reward-env, mlp-gamma0.95, mlp-gamma0.995, mlp-batch32, mlp-batch256, mlp-tau0.01, mlp-learning-starts1000,
               mlp-eps750, mlp-early-fraction0, mlp-weight-decay0, mlp-advantage0.9, mlp-reward-centred, mlp-centred-gamma0.95,
               mlp-all-actions, mlp-n-step3, mlp-n-step5,
               implicit, implicit-persistent, implicit-persistent-batch32, implicit-persistent-batch32-lattices1,
               implicit-persistent-batch32-recent, explicit-target-persistent-batch32, es-explicit-target-literal]
    baselines: [mlp, implicit]
    overrides: &screen_loop
      seeds: 3                     # ours: the issue's 3 seeds per point; a screen, not a protocol
      control: ddqn
      # the screen's reference loop: the defaults of CODE_VERSION 0.4.0 (acting regime, batch 128), around which its
      # variants change one setting; the persistent regime at batch 32, the defaults now, is its variant implicit-persistent-batch32
      ddqn: *acting_loop
  screens:
    table: "ours"
    title: one-seed screens of the NCA's loop around the defaults (DDQN, CartPole, new + implicit or explicit-target; seed 0 only)
    # ours: the points sessions 20-24 screened at one seed (a ~20-80 min NCA job each), kept apart from `sensitivity`'s
    # three-seed points so that a reproduction does not spend ~25 job hours turning exploration into protocol; baseline: the defaults
    variants: [implicit-persistent-batch32, implicit, implicit-gamma0.95, implicit-advantage0.9, implicit-persistent-steps12,
               explicit-target-persistent, implicit-persistent-batch32-centred, implicit-persistent-batch32-gamma0.995,
               implicit-persistent-batch32-lr3e-4, implicit-persistent-batch32-tau0.01, implicit-persistent-batch32-early0,
               implicit-persistent-batch32-burnin8, implicit-persistent-batch32-wide, implicit-persistent-batch32-lattices4,
               implicit-persistent-batch64-lattices1]
    baselines: [implicit-persistent-batch32]
    overrides: {<<: *screen_loop, seeds: 1}   # sensitivity's loop, so that each point's training is the one sensitivity stored
  lunarlander:
    table: "Figs. 19-20"
    title: DDQN vs ES on LunarLander-v3, 3x budget (explicit pre-training)
    variants: [ddqn, es, ddqn-explicit-target, es-explicit-target]
    overrides:
      env: {id: LunarLander-v3}
      # ours: one pre-training attempt per seed (attempts: 1, not 3): the thesis's explicit reading failed every attempt
      # at the CartPole lattice (11 of 11, seeds 0-3, session 26; ~13 min each), an attempt at 10 x 10 costs ~1.6x one at
      # 8 x 8 (the cells), and three would spend ~10 job hours to measure the same failure rate; explicit-target passed its
      # first attempt in 10 of 10 seeds here (pretraining-lunarlander), so its rows do not change
      pretrain: {method: explicit, attempts: 1}
      # paper: 3x the CartPole budget; the environment's shaped reward. ours: the TD loss in the output cell's units (Q / 50),
      # as Variengien fits targets; in Q's units the bound penalty was 2500x weaker against it, the lattice grew past its bound
      # and Q diverged (seed 1: mean Q 6 -> 2739 and loss inf at step 409; in cell units stable to step 2000, docs/training-loop.md)
      ddqn: &lunar_ddqn {steps: 10500, reward: env, td_units: cell}
      nca: {height: 10, width: 10, q_scale: 50.0}   # ours: 8 input cells + 4 output cells need a wider ring; Q of +-100s
      es: {generations: 150}         # paper: 3x
  lunarlander-large-sweep:
    table: "ours"
    title: the sweep behind lunarlander-large, a 12 x 12 lattice at 32 NCA steps per environment step against lunarlander's 10 x 10 at 24 (DDQN from explicit-target, LunarLander-v3; not in the thesis), and the mlp control at the budget and at 3x it
    # ours: one new point; the sweep's other point is lunarlander's own ddqn-explicit-target row (10 x 10, 24 steps, seeds
    # 0-2 of its ten). A 12 x 12 point at 24 steps would add ~4 job hours (three ~55 min DDQN seeds and their pre-trainings)
    # to a reproduction already ~46 job hours from done (session 26); at fire rate 0.5 a signal crosses ~0.5 cells a step,
    # so the larger lattice is tried with the steps that reach its outputs
    variants: [ddqn-explicit-target-steps32, mlp, mlp-steps31500]   # ours: the mlp rows are the loop's ceiling at the budget and at 3x it
    overrides:
      seeds: 3                     # ours: the issue's short sweep; the chosen point's seeds 0-2 are lunarlander-large's (copied by training key)
      env: {id: LunarLander-v3}
      ddqn: *lunar_ddqn            # lunarlander's budget, reward and TD units
      # ours: the thesis names the lattice as LunarLander's likely limit; 12 x 12 (144 cells) against lunarlander's 10 x 10.
      # A learning step costs ~1.4x 10 x 10's at 12 x 12 and ~3.2x at 16 x 16 (session 25, B = 32, AMD EPYC, loaded): 16 x 16
      # would put ten DDQN seeds near 24 job hours, past the reproduction's budget
      nca: &large_lattice {height: 12, width: 12, q_scale: 50.0}
  lunarlander-large:
    table: "ours"
    title: LunarLander on a larger lattice, 12 x 12 at 32 NCA steps per environment step, against lunarlander's 10 x 10 at 24 and the mlp control (DDQN from explicit-target, LunarLander-v3; not in the thesis)
    # ours: the issue's larger lattice, the sweep's point (lunarlander-large-sweep, seeds 0-2, copied by training key);
    # the 10 x 10 row is lunarlander's ddqn-explicit-target and the mlp the sweep's mlp, all three copied where stored
    variants: [ddqn-explicit-target-steps32, ddqn-explicit-target-10x10, mlp]
    overrides:
      env: {id: LunarLander-v3}
      ddqn: *lunar_ddqn            # the sweep's (and lunarlander's) budget, reward and TD units
      nca: *large_lattice

scales:
  full: {}                       # the paper's protocol counts with the sizes above
  long:                          # ours: 3x the paper's DDQN steps and ES generations, the budget at which DDQN learned
    ddqn: {steps: 10500}         # (table3/implicit seed 0: > 500 at step 4600; its best weights held 1441 steps on
    es: {generations: 150}       #  average over 20 fresh episodes, 17 of 20 above 500); the paper's 3500 never passed 500
  full-lattices4:                # full, with 4 lattice configurations per transition (readout noise, docs/feasibility.md)
    ddqn: {lattices: 4}
  smoke:                         # a first look in minutes: tiny budgets, 2 seeds
    seeds: 2
    env: {max_steps: 100}
    nca: {steps: 6, perception_width: 16, hidden_width: 16, channels: 8, pre_process_width: 8}
    # 10 pre-training steps cannot pass the success test: a smoke run is ungated, so it shows every stage
    pretrain: {steps: 10, start_steps: 10, batch: 8, pool_size: 32, fresh_per_batch: 2, corr_steps: 8, corr_warmup: 4, input_period: 4, xi_every: 5,
               gate_methods: []}
    ddqn: {steps: 20, batch: 8, lattice_pool: 32, early_memory: 40, memory: 200, eps_steps: 10, validate_every: 10, validate_episodes: 2}
    es: {generations: 3, mu: 4, episodes: 1}
    per_env:
      LunarLander-v3: {ddqn: {steps: 20}, es: {generations: 3}}
