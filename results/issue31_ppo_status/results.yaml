# The status recipe (results/issue31_dagger_status: DAgger's aggregate fitting the heads, optim.train=heads,
# actor.refinement_bev=64, actor.refinement_status=16, guidance.mode_weight=0) with the PPO objective on
# (guidance.ppo=true, optim.lr=1e-5, the actor's step a tenth of the fit's), beside the imitation model and the
# status recipe without it (test seeds 2000000-2000049, 50 per scenario); rebuilt by
#   .venv/bin/python benchmarks/results_table.py results/issue31_ppo_status/results.yaml
# Each PPO row is one training seed, evaluated as its run directory's last.pt (released since as
# ppo_status_s*/last.pt, heads only: the same weights); the intervals of a one-seed row
# are over the test episodes alone.  Seed 0 trained at 1e0455e (its worktree moved to ed7bc9f during iteration 16,
# whose val then failed; resumed at fcb9a17 from iteration 15, the same behaviour to the bit), seeds 1 and 2 at
# 8d5ade2 and fcb9a17.
tables:
  - title: "PPO + DAgger against DAgger only, the status recipe, 16 iterations (16,384 env steps), three training seeds each, on the 50 test seeds per scenario"
    per_scenario: true
    rows:
      - name: VeteranAD imitation
        closed_seeds:
          - [results/issue31_ppo250k/test50, results/issue14_default_pretrain/imitation.pt]
        pretrain: results/issue14_default_pretrain/pretrain_metrics.json
      - name: DAgger only with the ego status (the status recipe), seeds 0, 1 and 2 pooled
        closed_seeds:
          - [results/issue31_dagger_status/test50_status_s0, /tmp/runs/dagger_status_s0/last.pt]
          - [results/issue31_dagger_status/test50_status_s1, /tmp/runs/dagger_status_s1/last.pt]
          - [results/issue31_dagger_status/test50_status_s2, /tmp/runs/dagger_status_s2/last.pt]
        improvement_over: VeteranAD imitation
      - name: the same with the PPO objective (guidance.ppo=true, optim.lr=1e-5), seed 0, last.pt
        closed_seeds:
          - [results/issue31_ppo_status/test50_s0, /tmp/runs/ppostatus_s0/last.pt]
        improvement_over: VeteranAD imitation
      - name: the same with the PPO objective, seed 1, last.pt
        closed_seeds:
          - [results/issue31_ppo_status/test50_s1, /tmp/runs/ppostatus_s1/last.pt]
        improvement_over: VeteranAD imitation
      - name: the same with the PPO objective, seed 2, last.pt
        closed_seeds:
          - [results/issue31_ppo_status/test50_s2, /tmp/runs/ppostatus_s2/last.pt]
        improvement_over: VeteranAD imitation
      - name: PPO + DAgger with the ego status, seeds 0, 1 and 2 pooled
        closed_seeds:
          - [results/issue31_ppo_status/test50_s0, /tmp/runs/ppostatus_s0/last.pt]
          - [results/issue31_ppo_status/test50_s1, /tmp/runs/ppostatus_s1/last.pt]
          - [results/issue31_ppo_status/test50_s2, /tmp/runs/ppostatus_s2/last.pt]
        improvement_over: DAgger only with the ego status (the status recipe), seeds 0, 1 and 2 pooled
