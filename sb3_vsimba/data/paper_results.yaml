# The paper's published numbers that `sb3-vsimba report` sets beside a sweep (sb3_vsimba.report reads this file;
# nothing else holds them). Each value names where in the paper it is printed: the table or section, and the row.
# Paper: Kim et al., "V-Simba: Unleashing the Architectural Potential of RL in Visual Continuous Control".

table1:
  source: Table 1 ("Ablation Study", section 5.3 Ablation Study)
  caption: >-
    We exclude or modify each component in V-Simba and report their final performance on each benchmark,
    averaged over 3 random seeds. Each cell is highlighted based on their relative percentile difference to V-Simba.
  seeds: 3
  # Appendix "Environment Details", table "Environment details": total env. steps 1M on DMC, Adroit and Meta-World.
  env_steps: 1000000
  env_steps_source: Appendix "Environment Details", table "Environment details", row "Total env. steps"
  # The paper prints "value ± spread" and does not say what the spread is (standard deviation, standard error or a
  # confidence interval's half-width).
  spread: the paper does not say what ± is (standard deviation, standard error or half a confidence interval)
  # All (29): the V-Simba row equals its three columns weighted by their task counts (0.549); the ablation rows' All
  # values lie 0.009-0.013 above that weighted mean, which the paper does not explain.
  # Column key: title, the PAPER_TASKS benchmarks it averages over, its task count and metric (Table 1's header).
  columns:
    dmc: {title: DMC (18), benchmarks: [dmc-medium, dmc-hard], tasks: 18, metric: return / 1000}
    adroit: {title: Adroit (3), benchmarks: [adroit], tasks: 3, metric: success rate}
    metaworld: {title: Meta-World (8), benchmarks: [metaworld], tasks: 8, metric: success rate}
    all: {title: All (29), benchmarks: [dmc-medium, dmc-hard, adroit, metaworld], tasks: 29, metric: "-"}
  # The caption's colour classes of the relative difference (ablation - V-Simba) / V-Simba, each [low, high) but
  # "positive", which is (0.01, inf). The caption names no class for [-0.01, 0.01]: no cell of the table falls there.
  classes:
    - {name: positive, low: 0.01, high: null}
    - {name: mildly negative, low: -0.05, high: -0.01}
    - {name: damaging, low: -0.1, high: -0.05}
    - {name: catastrophic, low: -1.0, high: -0.1}
  # Rows: the sweep variant (sb3_vsimba.sweep.grid.VARIANTS) that runs the row, the row's label in Table 1, and per
  # column [value, spread, the cell's colour class in the paper] (no class for the V-Simba row, the reference).
  rows:
    - variant: vsimba
      row: V-Simba
      source: Table 1, row "V-Simba"
      cells:
        dmc: [0.467, 0.075, null]
        adroit: [0.725, 0.167, null]
        metaworld: [0.668, 0.115, null]
        all: [0.549, 0.060, null]
    - variant: no-ln
      row: (a) No Normalization Layers
      source: Table 1, row "(a) No Normalization Layers"
      cells:
        dmc: [0.442, 0.095, damaging]
        adroit: [0.694, 0.122, mildly negative]
        metaworld: [0.497, 0.167, catastrophic]
        all: [0.492, 0.081, catastrophic]
    - variant: no-input-norm
      row: (b) No Input Normalization
      source: Table 1, row "(b) No Input Normalization"
      cells:
        dmc: [0.401, 0.098, catastrophic]
        adroit: [0.612, 0.133, catastrophic]
        metaworld: [0.642, 0.158, mildly negative]
        all: [0.502, 0.083, damaging]
    - variant: ln-no-affine
      row: (c) LN -> LN w/o γ, β
      source: Table 1, row "(c) LN -> LN w/o γ, β"
      cells:
        dmc: [0.453, 0.073, mildly negative]
        adroit: [0.668, 0.133, damaging]
        metaworld: [0.586, 0.125, catastrophic]
        all: [0.522, 0.063, mildly negative]
    - variant: no-residual
      row: (d) No Residual Connection
      source: Table 1, row "(d) No Residual Connection"
      cells:
        dmc: [0.453, 0.098, mildly negative]
        adroit: [0.623, 0.178, catastrophic]
        metaworld: [0.618, 0.154, damaging]
        all: [0.526, 0.081, mildly negative]
    - variant: no-wd
      row: (e) No Weight Decay
      source: Table 1, row "(e) No Weight Decay"
      cells:
        dmc: [0.452, 0.099, mildly negative]
        adroit: [0.591, 0.144, catastrophic]
        metaworld: [0.513, 0.171, catastrophic]
        all: [0.492, 0.080, catastrophic]
    - variant: mse-critic
      row: (f) No Categorical Critic
      source: Table 1, row "(f) No Categorical Critic"
      cells:
        dmc: [0.441, 0.096, damaging]
        adroit: [0.591, 0.144, catastrophic]
        metaworld: [0.576, 0.167, catastrophic]
        all: [0.504, 0.079, damaging]
    - variant: no-reward-scaling
      row: (g) No Reward Scaling
      source: Table 1, row "(g) No Reward Scaling"
      cells:
        dmc: [0.439, 0.094, damaging]
        adroit: [0.683, 0.144, damaging]
        metaworld: [0.599, 0.158, catastrophic]
        all: [0.519, 0.080, damaging]

# Wall-clock hours per 1M DMC env steps (one seed, training with its evaluations).
compute:
  env_steps: 1000000
  rows:
    - variant: vsimba
      row: V-Simba
      hours: 4.8
      device: NVIDIA RTX 3090
      source: >-
        Introduction ("training time (5.4 -> 4.8 hours for 1M DMControl steps)") and Appendix "Compute Resources"
        ("We mainly use RTX3090 GPUs ..., which takes approximately 4.8 hours to finish a single seed experiment")
    - variant: drqv2
      row: DrQ-v2
      hours: 5.4
      device: a GPU the paper does not name (it mainly uses RTX 3090 GPUs, Appendix "Compute Resources")
      source: Introduction ("training time (5.4 -> 4.8 hours for 1M DMControl steps)")
  # Appendix "Hyperparameters", table "Hyperparameters": the setting these hours were measured with.
  setting: >-
    batch 256 and update-to-data ratio 1 (Appendix "Hyperparameters"), 84x84 RGB frames stacked by 3 (section 4.3
    V-Simba Architecture), action repeat 2 (Appendix "Environment Details")
