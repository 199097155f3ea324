# A model that plans (docs/evaluation.md, "A plan that plans"): about an hour on 2 CPU cores, end to end
# through the orchestrator. 300 exploration episodes; greedy stages K = 1, 2 trained longer than the demo's
# (K = 2: a re-plan costs less than at K = 3, and K = 3 scored within noise of K = 2 in the demo's tests);
# end-to-end fine-tuning on the model's own rollouts; then visual-foresight planning on the 59 reference
# tasks of docs/evaluation.md (two draws of goal episodes: 20 of seed 1000, 40 of seed 2000), beside the
# simulator oracle and random actions on the same tasks, with the paper's random shooting (140 x 10, 20
# steps).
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
  steps: 600
  batch_size: 4
  lr: 0.001
  checkpoint_every: 200
  log_every: 20
  feature_cache: true
  cache_dtype: float16
  per_module: {1: {steps: 1500}}
finetune:
  steps: 400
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
    max_steps: 20
    references: [oracle, random]
  - kind: plan
    env: tabletop-push
    tasks: runs/data/tabletop-push-goals-2000
    collect_tasks: {env: tabletop-push, episodes: 40, steps: 12, seed: 2000, policy: goal}
    trials: 39
    max_steps: 20
    references: [oracle, random]
resources:
  backend: local
  cpus_per_job: 1
  max_parallel: 2
  retries: 1
