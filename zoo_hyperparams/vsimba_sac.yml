# rl-zoo3 hyperparameters of VSimbaSAC: the paper's single set for all 29 tasks (Table 2; docs/recipe.md).
# `sb3-vsimba train --env ID` reads this file; override a value with `--hyperparams key:value`.
#
# Not written here because sb3-vsimba's trainer sets them per task (sb3_vsimba.train.VSimbaExperimentManager):
# - gamma: the TD-MPC2 heuristic clip(1 - 5 / L, 0.95, 0.995) of the suite's episode length L in agent steps
#   (DMC 0.99, Meta-World 0.98, Adroit 0.95), used by the agent and the reward scaling alike;
# - the env pipeline: 84x84 RGB pixels, action repeat 2 (env_kwargs to change it), the suite's time limit and
#   cameras, frame stack padding (DMC: copies of the reset frame; Meta-World: zeros).
# The frame-deduplicating replay buffer (about 11 GB for 1M env steps) is VSimbaSAC's default on frame stacks.

# DMC Medium (11 tasks)
vsimba/dmc-acrobot-swingup-v0: &vsimba
  policy: CnnPolicy
  n_timesteps: 500000         # agent steps = 1M environment steps at action repeat 2
  frame_stack: 3              # 3 RGB frames -> (9, 84, 84) uint8
  reward_scaling: true        # the paper's VecReturnScaling, outermost (above the frame stack)
  learning_rate: 1.0e-4       # AdamW, weight decay 1e-2 (VSimbaPolicy's default optimizer_kwargs)
  buffer_size: 1000000
  batch_size: 256
  learning_starts: 5000       # agent steps of uniform random actions
  train_freq: 1
  gradient_steps: -1          # one update per agent step for any n_envs: update-to-data ratio 1
  tau: 0.005
  n_steps: 3                  # 3-step returns
  ent_coef: auto_0.01         # learned temperature, initial 0.01; target entropy -|A| / 2
vsimba/dmc-cartpole-swingup_sparse-v0: *vsimba
vsimba/dmc-cheetah-run-v0: *vsimba
vsimba/dmc-finger-turn_easy-v0: *vsimba
vsimba/dmc-finger-turn_hard-v0: *vsimba
vsimba/dmc-hopper-hop-v0: *vsimba
vsimba/dmc-quadruped-run-v0: *vsimba
vsimba/dmc-quadruped-walk-v0: *vsimba
vsimba/dmc-reacher-easy-v0: *vsimba
vsimba/dmc-reacher-hard-v0: *vsimba
vsimba/dmc-walker-run-v0: *vsimba

# DMC Hard (7 tasks)
vsimba/dmc-dog-run-v0: *vsimba
vsimba/dmc-dog-trot-v0: *vsimba
vsimba/dmc-dog-stand-v0: *vsimba
vsimba/dmc-dog-walk-v0: *vsimba
vsimba/dmc-humanoid-run-v0: *vsimba
vsimba/dmc-humanoid-stand-v0: *vsimba
vsimba/dmc-humanoid-walk-v0: *vsimba

# Meta-World (8 tasks; the -sparse ones reward success only)
vsimba/metaworld-assembly-v0: *vsimba
vsimba/metaworld-disassemble-v0: *vsimba
vsimba/metaworld-pick-place-wall-v0: *vsimba
vsimba/metaworld-stick-pull-v0: *vsimba
vsimba/metaworld-coffee-push-sparse-v0: *vsimba
vsimba/metaworld-hammer-sparse-v0: *vsimba
vsimba/metaworld-soccer-sparse-v0: *vsimba
vsimba/metaworld-sweep-into-sparse-v0: *vsimba

# Adroit, sparse reward (3 tasks)
vsimba/adroit-door-sparse-v0: *vsimba
vsimba/adroit-hammer-sparse-v0: *vsimba
vsimba/adroit-pen-sparse-v0: *vsimba

# Demo tasks: small DMC tasks to try first on a CPU (not in the paper)
vsimba/dmc-cartpole-balance-v0: *vsimba
vsimba/dmc-cartpole-swingup-v0: *vsimba
vsimba/dmc-cup-catch-v0: *vsimba
vsimba/dmc-finger-spin-v0: *vsimba
vsimba/dmc-walker-walk-v0: *vsimba
