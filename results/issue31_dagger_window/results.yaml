# DAgger's aggregate fitting a refinement that reads F_BEV around the ego (optim.train=heads,
# actor.refinement_bev=64, guidance.ppo=false, guidance.mode_weight=0, guidance.refined_mode=driven, labels that are
# no plan left out), and the same with the PPO objective on, beside the imitation model (test seeds
# 2000000-2000049, 50 per scenario); rebuilt by
#   .venv/bin/python benchmarks/results_table.py results/issue31_dagger_window/results.yaml
# The imitation row was evaluated at 53443b5 (results/issue31_ppo250k/test50), the others at the revisions their
# report.md names, all on this host, each as its run directory's checkpoint before it was released (the released
# file holds the same weights without the training state; its manifest names the run). Each row is one training
# seed: the intervals are over the test episodes alone.
tables:
  - title: "DAgger on the heads with a refinement that reads F_BEV around the ego, without and with the PPO objective, 16,384 env steps, one training seed a row but the pooled one, on the 50 test seeds per scenario"
    per_scenario: true
    rows:
      - name: "oracle-driven-refine@2,2,0.2 on the imitation model (privileged: its argmax mode moved toward PDM-Closed's plan within the recipe's bounds, the perfect refinement DAgger's fit aims at)"
        closed: [results/issue31_dagger_window/test50_oracle_driven, "oracle-driven-refine@2,2,0.2:results/issue14_default_pretrain/imitation.pt"]
      - name: VeteranAD imitation
        closed_seeds:
          - [results/issue31_ppo250k/test50, results/issue14_default_pretrain/imitation.pt]
        pretrain: results/issue14_default_pretrain/pretrain_metrics.json
      - name: imitation + DAgger only, heads + F_BEV window, 16 iterations, seed 0, last.pt
        closed_seeds:
          - [results/issue31_dagger_window/test50, /tmp/runs/dagger_heads_valid_s0/last.pt]
        improvement_over: VeteranAD imitation
        pretrain: results/issue14_default_pretrain/pretrain_metrics.json
        ppo: results/issue31_dagger_window/dagger_s0/last.pt
      - name: the same with the PPO objective on (guidance.ppo=true) and the L1 toward the reachable target, seed 0, best.pt (iteration 16, the last)
        closed_seeds:
          - [results/issue31_dagger_window/test50_ppo_dagger, /tmp/runs/ppo_dagger_reach_s0/best.pt]
        improvement_over: VeteranAD imitation
        pretrain: results/issue14_default_pretrain/pretrain_metrics.json
        ppo: results/issue31_dagger_window/ppo_dagger_s0/best.pt
      - name: DAgger only again with the L1 toward the reachable target, seed 1, last.pt
        closed_seeds:
          - [results/issue31_dagger_window/test50_dagger_s1, /tmp/runs/dagger_reach_s1/last.pt]
        improvement_over: VeteranAD imitation
        pretrain: results/issue14_default_pretrain/pretrain_metrics.json
        ppo: results/issue31_dagger_window/dagger_reach_s1/last.pt
      - name: DAgger only with the L1 toward the reachable target, seed 2, last.pt
        closed_seeds:
          - [results/issue31_dagger_window/test50_dagger_s2, /tmp/runs/dagger_reach_s2/last.pt]
        improvement_over: VeteranAD imitation
        pretrain: results/issue14_default_pretrain/pretrain_metrics.json
        ppo: results/issue31_dagger_window/dagger_reach_s2/last.pt
      - name: DAgger only, seeds 0 (raw target), 1 and 2 (reachable target) pooled
        closed_seeds:
          - [results/issue31_dagger_window/test50, /tmp/runs/dagger_heads_valid_s0/last.pt]
          - [results/issue31_dagger_window/test50_dagger_s1, /tmp/runs/dagger_reach_s1/last.pt]
          - [results/issue31_dagger_window/test50_dagger_s2, /tmp/runs/dagger_reach_s2/last.pt]
        improvement_over: VeteranAD imitation
      - name: DAgger only with the mode cross-entropy on (guidance.mode_weight=1), reachable target, seed 0, last.pt
        closed_seeds:
          - [results/issue31_dagger_window/test50_dagger_ce_s0, /tmp/runs/dagger_ce_s0/last.pt]
        improvement_over: VeteranAD imitation
        pretrain: results/issue14_default_pretrain/pretrain_metrics.json
        ppo: results/issue31_dagger_window/dagger_ce_s0/last.pt
      - name: PPO + DAgger at a tenth of the actor's step (guidance.ppo=true, optim.lr=1e-5), reachable target, seed 0, last.pt
        closed_seeds:
          - [results/issue31_dagger_window/test50_ppo_dagger_lr1e5, /tmp/runs/ppo_dagger_lr1e5_s0/last.pt]
        improvement_over: VeteranAD imitation
        pretrain: results/issue14_default_pretrain/pretrain_metrics.json
        ppo: results/issue31_dagger_window/ppo_dagger_lr1e5_s0/last.pt
      - name: DAgger only with a wider window (actor.refinement_window=[4, 32, 12] m), reachable target, seed 0, last.pt
        closed_seeds:
          - [results/issue31_dagger_window/test50_dagger_wide_s0, /tmp/runs/dagger_wide_s0/last.pt]
        improvement_over: VeteranAD imitation
        pretrain: results/issue14_default_pretrain/pretrain_metrics.json
        ppo: results/issue31_dagger_window/dagger_wide_s0/last.pt
      - name: DAgger only with the wider window, seed 1, last.pt
        closed_seeds:
          - [results/issue31_dagger_window/test50_dagger_wide_s1, /tmp/runs/dagger_wide_s1/last.pt]
        improvement_over: VeteranAD imitation
        pretrain: results/issue14_default_pretrain/pretrain_metrics.json
        ppo: results/issue31_dagger_window/dagger_wide_s1/last.pt
      - name: DAgger only with the wider window, seeds 0 and 1 pooled
        closed_seeds:
          - [results/issue31_dagger_window/test50_dagger_wide_s0, /tmp/runs/dagger_wide_s0/last.pt]
          - [results/issue31_dagger_window/test50_dagger_wide_s1, /tmp/runs/dagger_wide_s1/last.pt]
        improvement_over: VeteranAD imitation
      - name: "DAgger only, seed 0, the 250k-step run (guidance.aggregate_frames=100000) at iteration 69 (70,656 env steps; a copy of its last.pt, not released: the run goes on)"
        closed_seeds:
          - [results/issue31_dagger250k/test50_it69, /tmp/runs/dagger250k_snap/last.pt]
        improvement_over: VeteranAD imitation
