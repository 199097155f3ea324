# A model that plans (docs/evaluation.md, "A plan that plans"), end to end through the orchestrator.
# Measured on 2 CPU cores (bf16), one submission from a fresh clone: 24.1 min; the final model beats
# copy-last-frame by 3.08 dB / 0.018 SSIM and solves 39% +- 6 of the 59 tasks (oracle 68%, random 7%).
# The demo's recipe on 2.5x the exploration data (300 episodes) with a longer stage 1 (every later stage
# decodes through its frozen pixel decoder); greedy K = 1, 2; end-to-end fine-tuning on the model's own
# rollouts; then visual-foresight planning on the 59 reference tasks of docs/evaluation.md (two draws of
# goal episodes: 20 of seed 1000, 40 of seed 2000), beside the simulator oracle and random actions on the
# same tasks and planner: random shooting 64 x 10 (the paper: 140), 20 steps, executing at least 3
# actions a plan (min_prefix; the paper: 1).
name: tabletop
seed: 0
dataset:
  root: runs/data/tabletop-push-explore-300
  collect: {env: tabletop-push, episodes: 300, steps: 20, workers: 2, seed: 0, policy: explore}
  resolution: 64
  context: 2
  horizon: 10
model:
  preset: demo
  modules: 2
stages:
  steps: 300
  batch_size: 4
  lr: 0.001
  checkpoint_every: 100
  log_every: 20
  feature_cache: true
  cache_dtype: float16
  per_module: {1: {steps: 1200}}
finetune:
  steps: 200
  batch_size: 4
  lr: 0.0003
  lr_schedule: cosine
  rollout: true
evaluations:
  - {kind: video, samples: 3, windows: 64, per_stage: true}
  - kind: plan
    env: tabletop-push
    tasks: runs/data/tabletop-push-goals
    collect_tasks: {env: tabletop-push, episodes: 20, steps: 12, seed: 1000, policy: goal}
    trials: 20
    sequences: 64        # the demo's; at the paper's 140 the model's planning alone would take ~70 min here
    max_steps: 20
    min_prefix: 3
    references: [oracle, random]
  - kind: plan
    env: tabletop-push
    tasks: runs/data/tabletop-push-goals-2000
    collect_tasks: {env: tabletop-push, episodes: 40, steps: 12, seed: 2000, policy: goal}
    trials: 39
    sequences: 64
    max_steps: 20
    min_prefix: 3
    references: [oracle, random]
resources:
  backend: local
  cpus_per_job: 2        # as the demo: the stages and the model's planning are the critical path
  # max_parallel: the default, cores / cpus_per_job, as the demo (docs/orchestrator.md, "Backends")
  retries: 1
