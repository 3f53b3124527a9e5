# The status recipe (results/issue31_dagger_status) with the frames where the expert brakes beyond the refined
# mode's reach weighing 5 in the DAgger fit (guidance.brake_weight=5; 7-8 % of the aggregate's frames), beside the
# imitation model and the status recipe (test seeds 2000000-2000049, 50 per scenario); rebuilt by
#   .venv/bin/python benchmarks/results_table.py results/issue31_brake_weight/results.yaml
# One training seed at eaebcb8, evaluated as its run directory's last.pt (released since as brake5_s0/last.pt,
# heads only: the same weights); its intervals are over
# the test episodes alone.  A second seed was stopped at its start for the 250k run.
tables:
  - title: "The DAgger fit weighing the expert's stops (guidance.brake_weight=5), the status recipe, 16 iterations (16,384 env steps), on the 50 test seeds per scenario"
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
      - name: the same with guidance.brake_weight=5, seed 0, last.pt
        closed_seeds:
          - [results/issue31_brake_weight/test50_s0, /tmp/runs/brake5_s0/last.pt]
        improvement_over: VeteranAD imitation
