# The issue-15 comparison (results/issue15_ppo/README.md), rebuilt from the files here by
#   .venv/bin/python benchmarks/results_table.py results/issue15_ppo/results.yaml
tables:
  - title: "PPO from the shipped imitation checkpoint, 24 iterations (24,576 env steps): the reward signal, a second seed, the aux perception losses (test seeds 2000000-2000049, 50 per scenario)"
    per_scenario: true
    rows:
      - name: PDM-Closed-style expert (privileged)
        closed: [results/issue15_ppo/test50, pdm-closed]
      - name: VeteranAD imitation
        closed: [results/issue15_ppo/test50, results/issue14_default_pretrain/imitation.pt]
      - name: imitation + PPO, terminal penalty 0
        closed: [results/issue15_ppo/test50, results/issue15_ppo/penalty0/best.pt]
        ppo: results/issue15_ppo/penalty0/best.pt
      - name: imitation + PPO, terminal penalty 10
        closed: [results/issue15_ppo/test50, results/issue15_ppo/penalty10/best.pt]
        ppo: results/issue15_ppo/penalty10/best.pt
      - name: imitation + PPO, terminal penalty 10, lr 3e-4
        closed: [results/issue15_ppo/test50, results/issue15_ppo/penalty10_lr3e-4/last.pt]
        ppo: results/issue15_ppo/penalty10_lr3e-4/last.pt
      - name: imitation + PPO, terminal penalty 0, training seed 1 (last.pt; its val never beat the initial policy)
        closed: [results/issue15_ppo/test50_seed1, results/issue15_ppo/penalty0_seed1/last.pt]
        ppo: results/issue15_ppo/penalty0_seed1/last.pt
      - name: imitation + PPO + aux perception losses, encoder frozen (last.pt; its val never beat the initial policy)
        closed: [results/issue15_ppo/test50_aux, results/issue15_ppo/aux1/last.pt]
        ppo: results/issue15_ppo/aux1/last.pt
