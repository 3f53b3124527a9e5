# Issue 16 part 1: PPO from scratch (no imitation) at the shipped imitation + PPO run's budget, 24 iterations of
# configs/ppo.yaml (results/issue16_ppo_scratch/README.md), beside the issue-15 rows on the same 50 test seeds per
# scenario; rebuilt from the files here by
#   .venv/bin/python benchmarks/results_table.py results/issue16_ppo_scratch/results.yaml
tables:
  - title: "PPO from scratch against imitation + PPO, 24 iterations (24,576 env steps) each (test seeds 2000000-2000049, 50 per scenario)"
    per_scenario: true
    rows:
      - name: PDM-Closed-style expert (privileged)
        closed: [results/issue15_ppo/test50, pdm-closed]
      - name: VeteranAD imitation
        closed: [results/issue15_ppo/test50, results/issue14_default_pretrain/imitation.pt]
        pretrain: results/issue14_default_pretrain/pretrain_metrics.json
      - name: VeteranAD imitation + PPO (configs/ppo.yaml, terminal penalty 0)
        closed: [results/issue15_ppo/test50, results/issue15_ppo/penalty0/best.pt]
        pretrain: results/issue14_default_pretrain/pretrain_metrics.json
        ppo: results/issue15_ppo/penalty0/best.pt
      - name: PPO from scratch, agents MLP (privileged)
        closed: [results/issue16_ppo_scratch/mlp/test50, results/issue16_ppo_scratch/mlp/best.pt]
        ppo: results/issue16_ppo_scratch/mlp/best.pt
      - name: PPO from scratch, VeteranAD actor
        closed: [results/issue16_ppo_scratch/veteranad/test50, results/issue16_ppo_scratch/veteranad/best.pt]
        ppo: results/issue16_ppo_scratch/veteranad/best.pt
