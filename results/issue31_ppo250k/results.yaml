# 250k env steps of PPO with the heads only, and a short expert-guidance screening, beside the imitation model
# evaluated in the same run on this host (test seeds 2000000-2000049, 50 per scenario); rebuilt by
#   .venv/bin/python benchmarks/results_table.py results/issue31_ppo250k/results.yaml
# Each row is one training seed: the intervals are over the test episodes alone (envs.intervals).
tables:
  - title: "PPO at 250k env steps (heads only) and expert guidance (a 24-iteration screening), one training seed each, on the 50 test seeds per scenario"
    per_scenario: true
    rows:
      - name: PDM-Closed-style expert (privileged; evaluated at an earlier revision, results/issue15_ppo/test50)
        closed: [results/issue15_ppo/test50, pdm-closed]
      - name: VeteranAD imitation (evaluated beside the rows below)
        closed_seeds:
          - [results/issue31_ppo250k/test50, results/issue14_default_pretrain/imitation.pt]
        pretrain: results/issue14_default_pretrain/pretrain_metrics.json
      - name: imitation + PPO, heads only, 245 iterations (250,880 env steps), seed 0, best.pt (iteration 196)
        closed_seeds:
          - [results/issue31_ppo250k/test50, results/issue31_ppo250k/heads_s0/best.pt]
        improvement_over: VeteranAD imitation (evaluated beside the rows below)
        pretrain: results/issue14_default_pretrain/pretrain_metrics.json
        ppo: results/issue31_ppo250k/heads_s0/best.pt
      - name: imitation + PPO + expert guidance (coef 1 -> 0.1, delta_max [2, 2, 0.2], lr 3e-4), heads only, 24 iterations, seed 0, best.pt (iteration 12; screening)
        closed_seeds:
          - [results/issue31_ppo250k/test50, results/issue31_guidance_screen/best.pt]
        improvement_over: VeteranAD imitation (evaluated beside the rows below)
        pretrain: results/issue14_default_pretrain/pretrain_metrics.json
        ppo: results/issue31_guidance_screen/best.pt
