# DAgger on the heads (the recipe of results/issue31_dagger_window: optim.train=heads, actor.refinement_bev=64,
# guidance.ppo=false, guidance.mode_weight=0, guidance.refined_mode=driven) with the refinement also reading the
# ego status (actor.refinement_status=16: speed, acceleration, yaw rate and the driving command), beside the
# imitation model and DAgger without it (test seeds 2000000-2000049, 50 per scenario); rebuilt by
#   .venv/bin/python benchmarks/results_table.py results/issue31_dagger_status/results.yaml
# Each new row is one training seed at 4083b00, evaluated as its run directory's last.pt before it was released
# (the released file holds the same weights without the training state; its manifest names the run): the
# intervals of a one-seed row are over the test episodes alone.
tables:
  - title: "DAgger on the heads with the ego status in the refinement's input, 16 iterations (16,384 env steps), on the 50 test seeds per scenario"
    per_scenario: true
    rows:
      - name: VeteranAD imitation
        closed_seeds:
          - [results/issue31_ppo250k/test50, results/issue14_default_pretrain/imitation.pt]
        pretrain: results/issue14_default_pretrain/pretrain_metrics.json
      - name: DAgger only (no ego status), seeds 0, 1 and 2 pooled
        closed_seeds:
          - [results/issue31_dagger_window/test50, /tmp/runs/dagger_heads_valid_s0/last.pt]
          - [results/issue31_dagger_window/test50_dagger_s1, /tmp/runs/dagger_reach_s1/last.pt]
          - [results/issue31_dagger_window/test50_dagger_s2, /tmp/runs/dagger_reach_s2/last.pt]
        improvement_over: VeteranAD imitation
      - name: DAgger only with the ego status (actor.refinement_status=16), seed 0, last.pt
        closed_seeds:
          - [results/issue31_dagger_status/test50_status_s0, /tmp/runs/dagger_status_s0/last.pt]
        improvement_over: VeteranAD imitation
        pretrain: results/issue14_default_pretrain/pretrain_metrics.json
        ppo: results/issue31_dagger_status/dagger_status_s0/last.pt
      - name: DAgger only with the ego status, seed 1, last.pt
        closed_seeds:
          - [results/issue31_dagger_status/test50_status_s1, /tmp/runs/dagger_status_s1/last.pt]
        improvement_over: VeteranAD imitation
        pretrain: results/issue14_default_pretrain/pretrain_metrics.json
        ppo: results/issue31_dagger_status/dagger_status_s1/last.pt
      - name: DAgger only with the ego status, seed 2, last.pt
        closed_seeds:
          - [results/issue31_dagger_status/test50_status_s2, /tmp/runs/dagger_status_s2/last.pt]
        improvement_over: VeteranAD imitation
        pretrain: results/issue14_default_pretrain/pretrain_metrics.json
        ppo: results/issue31_dagger_status/dagger_status_s2/last.pt
      - name: DAgger only with the ego status, seeds 0, 1 and 2 pooled
        closed_seeds:
          - [results/issue31_dagger_status/test50_status_s0, /tmp/runs/dagger_status_s0/last.pt]
          - [results/issue31_dagger_status/test50_status_s1, /tmp/runs/dagger_status_s1/last.pt]
          - [results/issue31_dagger_status/test50_status_s2, /tmp/runs/dagger_status_s2/last.pt]
        improvement_over: VeteranAD imitation
