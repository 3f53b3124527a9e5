# optim.train=heads against optim.train=planning at equal steps (results/issue30_heads_vs_planning/README.md), beside
# the expert and the imitation model on the same 50 test seeds per scenario; rebuilt from the files here by
#   .venv/bin/python benchmarks/results_table.py results/issue30_heads_vs_planning/results.yaml
tables:
  - title: "Heads only against planning trains: the short recipe, 12 iterations (12,288 env steps), training seed 0, one run each (test seeds 2000000-2000049, 50 per scenario)"
    per_scenario: true
    rows:
      - name: PDM-Closed-style expert (privileged)
        closed: [results/issue15_ppo/test50, pdm-closed]
      - name: VeteranAD imitation
        closed: [results/issue15_ppo/test50, results/issue14_default_pretrain/imitation.pt]
      - name: imitation + PPO, optim.train=heads (best.pt, iteration 8)
        closed: [results/issue30_heads_vs_planning/test50, runs/cmp_heads/best.pt]
        ppo: results/issue30_heads_vs_planning/heads/best.pt
      - name: imitation + PPO, optim.train=planning (best.pt, iteration 8)
        closed: [results/issue30_heads_vs_planning/test50, runs/cmp_planning/best.pt]
        ppo: results/issue30_heads_vs_planning/planning/best.pt
