# Expert guidance on the planning: PPO under the progress reward with the on-policy PDM-Closed labels' imitation
# loss in every minibatch, the planning trained (perception frozen), 100 iterations, beside the imitation model and
# the heads-only progress run (test seeds 2000000-2000049, 50 per scenario); rebuilt by
#   .venv/bin/python benchmarks/results_table.py results/issue31_guidance_planning/results.yaml
# The imitation row was evaluated at 53443b5 (results/issue31_ppo250k/test50), the progress row at f01b173, the
# planning rows at 8983b34, all on this host. Each row is one training seed: the intervals are over the test
# episodes alone (envs.intervals).
tables:
  - title: "Expert guidance on the planning (a 100-iteration screening), one training seed, on the 50 test seeds per scenario"
    per_scenario: true
    rows:
      - name: VeteranAD imitation
        closed_seeds:
          - [results/issue31_ppo250k/test50, results/issue14_default_pretrain/imitation.pt]
        pretrain: results/issue14_default_pretrain/pretrain_metrics.json
      - name: imitation + PPO, heads only, 250,880 env steps, reward.form=progress, seed 0, best.pt (iteration 245, the last)
        closed_seeds:
          - [results/issue31_progress_reward/test50, results/issue31_progress_reward/heads_s0/best.pt]
        improvement_over: VeteranAD imitation
        pretrain: results/issue14_default_pretrain/pretrain_metrics.json
        ppo: results/issue31_progress_reward/heads_s0/best.pt
      - name: imitation + PPO + expert guidance (coef 1), planning trained, delta_max [2, 2, 0.2], reward.form=progress, seed 0, best.pt (iteration 60; screening)
        closed_seeds:
          - [results/issue31_guidance_planning/test50, results/issue31_guidance_planning/planning_s0/best.pt]
        improvement_over: VeteranAD imitation
        pretrain: results/issue14_default_pretrain/pretrain_metrics.json
        ppo: results/issue31_guidance_planning/planning_s0/best.pt
      - name: the same, last.pt (iteration 100; screening)
        closed_seeds:
          - [results/issue31_guidance_planning/test50, results/issue31_guidance_planning/planning_s0/last.pt]
        improvement_over: VeteranAD imitation
        pretrain: results/issue14_default_pretrain/pretrain_metrics.json
        ppo: results/issue31_guidance_planning/planning_s0/last.pt
