# The paper's ablations on our data (README, "Ablations"): one sweep, four members sharing the demo's
# data, goal tasks and -- through job keys -- its greedy stages 1-3, so after `make demo` only module 4,
# the baselines and the evaluations run.
#   greedy:  greedy K = 1..4 (Ablation 1, every stage scored) + end-to-end fine-tuning (Ablation 2)
#   e2e:     all four modules end to end from scratch, the greedy member's total budget (Ablation 2)
#   uniform: greedy K = 1..4 with a N(0, I) prior instead of the learned one (Ablation 4)
#   svg:     the SVG'-style baseline, end to end, at the greedy stages' peak training memory
#            (svg-demo: 210 MB per step against 213 MB for the largest greedy stage, batch 4, estimated
#            with profiling.step.profile_step; `ghvae memory` prints the GHVAE side)
name: ablations
seed: 0
dataset:
  root: runs/data/tabletop-push-explore
  collect: {env: tabletop-push, episodes: 120, steps: 20, workers: 1, seed: 0, policy: explore}
  resolution: 64
  context: 2
  horizon: 10
model:
  preset: demo
  modules: 4
stages:
  steps: 150
  batch_size: 4
  lr: 0.002
  checkpoint_every: 50
  log_every: 10
  feature_cache: true
  cache_dtype: float16
finetune:
  steps: 50
  lr: 0.0003
evaluations:
  - {kind: video, samples: 3, windows: 32, per_stage: true}
  - kind: plan
    env: tabletop-push
    tasks: runs/data/tabletop-push-goals
    collect_tasks: {env: tabletop-push, episodes: 20, steps: 12, seed: 1000, policy: goal}
    trials: 4
    max_steps: 20
    references: [oracle, random]
resources:
  backend: local
  cpus_per_job: 1
  max_parallel: 2
  retries: 1
sweep:
  members:
    - {}
    - {stages.mode: end-to-end, stages.steps: 650, finetune: null}
    - {model.prior: uniform, finetune: null}
    - {model.preset: svg-demo, model.modules: 1, stages.mode: end-to-end, stages.steps: 650, finetune: null}
