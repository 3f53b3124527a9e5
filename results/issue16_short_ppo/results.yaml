# Issue 16: PPO in 12 iterations (results/issue16_short_ppo/README.md), beside the issue-15 runs on the same 50 test
# seeds per scenario; rebuilt from the files here by
#   .venv/bin/python benchmarks/results_table.py results/issue16_short_ppo/results.yaml
tables:
  - title: "PPO in 12 iterations (12,288 env steps) from the shipped imitation checkpoint, the short-run recipe (test seeds 2000000-2000049, 50 per scenario)"
    per_scenario: true
    rows:
      - name: PDM-Closed-style expert (privileged)
        closed: [results/issue15_ppo/test50, pdm-closed]
      - name: VeteranAD imitation
        closed: [results/issue15_ppo/test50, results/issue14_default_pretrain/imitation.pt]
      - name: imitation + PPO, configs/ppo.yaml, 24 iterations (terminal penalty 0)
        closed: [results/issue15_ppo/test50, results/issue15_ppo/penalty0/best.pt]
        ppo: results/issue15_ppo/penalty0/best.pt
      - name: imitation + PPO, short recipe, seed 0 (best.pt, iteration 4)
        closed: [results/issue16_short_ppo/test50, results/issue16_short_ppo/seed0/best.pt]
        ppo: results/issue16_short_ppo/seed0/best.pt
      - name: imitation + PPO, short recipe, seed 1 (last.pt, iteration 12, which eval.best_by ranks first)
        closed: [results/issue16_short_ppo/test50, results/issue16_short_ppo/seed1/last.pt]
        ppo: results/issue16_short_ppo/seed1/last.pt
