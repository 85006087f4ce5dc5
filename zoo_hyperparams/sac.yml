# rl-zoo3 hyperparameters of SB3's stock SAC("CnnPolicy") on the same tasks: the side-by-side baseline.
# `sb3-vsimba train --algo sac --env ID` reads this file.
#
# Same environments, frame stack, action repeat, training budget, batch, warm-up and discount (the suite's
# heuristic, set by sb3-vsimba's trainer) as vsimba_sac.yml; everything else is SB3's SAC default: NatureCNN
# encoders (one per actor and critic), twin MLP critics [256, 256], Adam 3e-4, 1-step returns, target entropy
# -|A|, no reward scaling, no augmentation.
# The replay buffer is sb3-vsimba's FrameStackReplayBuffer with 1-step returns: it samples exactly what SB3's
# ReplayBuffer would, but 1M env steps fit in about 11 GB instead of 63.5 GB.

# DMC Medium (11 tasks)
vsimba/dmc-acrobot-swingup-v0: &sac
  policy: CnnPolicy
  n_timesteps: 500000         # agent steps = 1M environment steps at action repeat 2
  frame_stack: 3
  reward_scaling: false
  buffer_size: 1000000
  batch_size: 256
  learning_starts: 5000
  replay_buffer_class: sb3_vsimba.buffers.FrameStackReplayBuffer
  replay_buffer_kwargs: "dict(n_stack=3, n_steps=1)"   # gamma: the model's
vsimba/dmc-cartpole-swingup_sparse-v0: *sac
vsimba/dmc-cheetah-run-v0: *sac
vsimba/dmc-finger-turn_easy-v0: *sac
vsimba/dmc-finger-turn_hard-v0: *sac
vsimba/dmc-hopper-hop-v0: *sac
vsimba/dmc-quadruped-run-v0: *sac
vsimba/dmc-quadruped-walk-v0: *sac
vsimba/dmc-reacher-easy-v0: *sac
vsimba/dmc-reacher-hard-v0: *sac
vsimba/dmc-walker-run-v0: *sac

# DMC Hard (7 tasks)
vsimba/dmc-dog-run-v0: *sac
vsimba/dmc-dog-trot-v0: *sac
vsimba/dmc-dog-stand-v0: *sac
vsimba/dmc-dog-walk-v0: *sac
vsimba/dmc-humanoid-run-v0: *sac
vsimba/dmc-humanoid-stand-v0: *sac
vsimba/dmc-humanoid-walk-v0: *sac

# Meta-World (8 tasks; the -sparse ones reward success only)
vsimba/metaworld-assembly-v0: *sac
vsimba/metaworld-disassemble-v0: *sac
vsimba/metaworld-pick-place-wall-v0: *sac
vsimba/metaworld-stick-pull-v0: *sac
vsimba/metaworld-coffee-push-sparse-v0: *sac
vsimba/metaworld-hammer-sparse-v0: *sac
vsimba/metaworld-soccer-sparse-v0: *sac
vsimba/metaworld-sweep-into-sparse-v0: *sac

# Adroit, sparse reward (3 tasks)
vsimba/adroit-door-sparse-v0: *sac
vsimba/adroit-hammer-sparse-v0: *sac
vsimba/adroit-pen-sparse-v0: *sac

# Demo tasks: small DMC tasks to try first on a CPU (not in the paper)
vsimba/dmc-cartpole-balance-v0: *sac
vsimba/dmc-cartpole-swingup-v0: *sac
vsimba/dmc-cup-catch-v0: *sac
vsimba/dmc-finger-spin-v0: *sac
vsimba/dmc-walker-walk-v0: *sac
