# A model that plans (docs/evaluation.md, "A plan that plans"), end to end through the orchestrator.
# Not yet run: sized for an hour on 2 CPU cores from the demo's job times (about 50 min at their
# fastest, an estimate: docs/evaluation.md). The demo's recipe on 2.5x the exploration data (300 episodes) with a longer stage 1 (every
# later stage decodes through its frozen pixel decoder; in the demo a longer stage 2 or fine-tuning
# gained < 0.1 dB: docs/demo.md); greedy K = 1, 2 (a re-plan at K = 2 costs less than at K = 3, which
# scored within noise of K = 2 in the demo's tests); end-to-end fine-tuning on the model's own rollouts;
# then visual-foresight planning on the 59 reference tasks of docs/evaluation.md (two draws of goal
# episodes: 20 of seed 1000, 40 of seed 2000), beside the simulator oracle and random actions on the same
# tasks, with the paper's random shooting (140 x 10, 20 steps), executing at least 3 actions a plan
# (min_prefix; the paper: 1).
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
    max_steps: 20
    min_prefix: 3
    references: [oracle, random]
  - kind: plan
    env: tabletop-push
    tasks: runs/data/tabletop-push-goals-2000
    collect_tasks: {env: tabletop-push, episodes: 40, steps: 12, seed: 2000, policy: goal}
    trials: 39
    max_steps: 20
    min_prefix: 3
    references: [oracle, random]
resources:
  backend: local
  cpus_per_job: 2        # as the demo: the stages and the model's planning are the critical path
  max_parallel: 2
  retries: 1
