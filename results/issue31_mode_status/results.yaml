# DAgger on the heads with the ego status in the refinement (results/issue31_dagger_status) and now in the residual
# on the mode logits too (actor.mode_residual_status=16) with the mode cross-entropy on (guidance.mode_weight=1),
# beside the imitation model and the status recipe (test seeds 2000000-2000049, 50 per scenario); rebuilt by
#   .venv/bin/python benchmarks/results_table.py results/issue31_mode_status/results.yaml
# Each new row is one training seed, evaluated as its run directory's last.pt; the intervals of a one-seed row are
# over the test episodes alone.  nearest_s0: 14d3f32 (guidance.mode_target=nearest, the mode nearest the expert plan);
# nearest_s1: the same code (stopped at iteration 5 and resumed with --resume); out_of_reach_s0: d89187d;
# mode_bev_s0 (F_BEV's window in the mode residual too): fcb9a17.  nearest_s0/ and mode_bev_s0/ hold the released
# last.pt (the same weights, heads only).
tables:
  - title: "The mode choice reads the ego status: DAgger on the heads, 16 iterations (16,384 env steps), on the 50 test seeds per scenario"
    per_scenario: true
    rows:
      - name: VeteranAD imitation
        closed_seeds:
          - [results/issue31_ppo250k/test50, results/issue14_default_pretrain/imitation.pt]
        pretrain: results/issue14_default_pretrain/pretrain_metrics.json
      - name: DAgger only with the ego status in the refinement, seeds 0, 1 and 2 pooled
        closed_seeds:
          - [results/issue31_dagger_status/test50_status_s0, /tmp/runs/dagger_status_s0/last.pt]
          - [results/issue31_dagger_status/test50_status_s1, /tmp/runs/dagger_status_s1/last.pt]
          - [results/issue31_dagger_status/test50_status_s2, /tmp/runs/dagger_status_s2/last.pt]
        improvement_over: VeteranAD imitation
      - name: the same with the status in the mode residual and the cross-entropy toward the nearest mode (mode_target=nearest), seed 0, last.pt
        closed_seeds:
          - [results/issue31_mode_status/test50_nearest_s0, /tmp/runs/modestatus_s0/last.pt]
        improvement_over: VeteranAD imitation
        pretrain: results/issue14_default_pretrain/pretrain_metrics.json
        ppo: results/issue31_mode_status/nearest_s0/last.pt
      - name: the same (mode_target=nearest), seed 1, last.pt
        closed_seeds:
          - [results/issue31_mode_status/test50_nearest_s1, /tmp/runs/modestatus_s1/last.pt]
        improvement_over: VeteranAD imitation
      - name: the same (mode_target=nearest), seeds 0 and 1 pooled
        closed_seeds:
          - [results/issue31_mode_status/test50_nearest_s0, /tmp/runs/modestatus_s0/last.pt]
          - [results/issue31_mode_status/test50_nearest_s1, /tmp/runs/modestatus_s1/last.pt]
        improvement_over: VeteranAD imitation
      - name: the same with the cross-entropy toward the nearest mode only where the driven mode strays across past its reach (mode_target=out_of_reach), seed 0, last.pt
        closed_seeds:
          - [results/issue31_mode_status/test50_out_of_reach_s0, /tmp/runs/modereach_s0/last.pt]
        improvement_over: VeteranAD imitation
      - name: the nearest target with F_BEV's window in the mode residual too (actor.mode_residual_bev=64), seed 0, last.pt
        closed_seeds:
          - [results/issue31_mode_status/test50_mode_bev_s0, /tmp/runs/modebev_s0/last.pt]
        improvement_over: VeteranAD imitation
