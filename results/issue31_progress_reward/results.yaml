# 250k env steps of PPO with the heads only under the CaRL-style progress reward (env.reward.form=progress), beside
# the same run under the per-step PDMS reward and the imitation model (test seeds 2000000-2000049, 50 per
# scenario); rebuilt by
#   .venv/bin/python benchmarks/results_table.py results/issue31_progress_reward/results.yaml
# The imitation and PDMS-reward rows were evaluated at 53443b5 (results/issue31_ppo250k/test50); this host gave the
# identical imitation episodes again at 57b220c (veteranad evaluate --episodes 1) on the first seed of each scenario, so the rows compare.
# Each row is one training seed: the intervals are over the test episodes alone (envs.intervals).
tables:
  - title: "PPO at 250k env steps (heads only), per-step PDMS reward against the progress reward, one training seed each, on the 50 test seeds per scenario"
    per_scenario: true
    rows:
      - name: PDM-Closed-style expert (privileged; evaluated at an earlier revision, results/issue15_ppo/test50)
        closed: [results/issue15_ppo/test50, pdm-closed]
      - name: VeteranAD imitation
        closed_seeds:
          - [results/issue31_ppo250k/test50, results/issue14_default_pretrain/imitation.pt]
        pretrain: results/issue14_default_pretrain/pretrain_metrics.json
      - name: imitation + PPO, heads only, 250,880 env steps, reward.form=pdms, seed 0, best.pt (iteration 196)
        closed_seeds:
          - [results/issue31_ppo250k/test50, results/issue31_ppo250k/heads_s0/best.pt]
        improvement_over: VeteranAD imitation
        pretrain: results/issue14_default_pretrain/pretrain_metrics.json
        ppo: results/issue31_ppo250k/heads_s0/best.pt
      - name: imitation + PPO, heads only, 250,880 env steps, reward.form=progress, seed 0, best.pt (iteration 245, the last)
        closed_seeds:
          - [results/issue31_progress_reward/test50, results/issue31_progress_reward/heads_s0/best.pt]
        improvement_over: VeteranAD imitation
        pretrain: results/issue14_default_pretrain/pretrain_metrics.json
        ppo: results/issue31_progress_reward/heads_s0/best.pt
