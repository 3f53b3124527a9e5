# The status recipe (results/issue31_dagger_status) with the refinement reading the env's true agents too
# (actor.refinement_agents=32 actor.refinement_agents_from=privileged: the 16 nearest agents' boxes, embedded and
# max-pooled), a diagnosis of whether the perception of the other vehicles is what its intersection collisions lack;
# beside the imitation model and the status recipe (test seeds 2000000-2000049, 50 per scenario); rebuilt by
#   .venv/bin/python benchmarks/results_table.py results/issue31_agents/results.yaml
# One training seed at 8a66f1e, evaluated as its run directory's last.pt (released as priv_s0/last.pt, heads only:
# the same weights); its intervals are over the test episodes alone.  Not a camera-only policy.  The same with the
# planner's detected boxes (refinement_agents_from=detected) was stopped at its iteration 3 for the 250k run.
tables:
  - title: "The refinement reading the true agents (actor.refinement_agents_from=privileged), the status recipe, 16 iterations (16,384 env steps), on the 50 test seeds per scenario"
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
      - name: the same with the true agents in the refinement (privileged), seed 0, last.pt
        closed_seeds:
          - [results/issue31_agents/test50_priv_s0, /tmp/runs/agents_priv_s0/last.pt]
        improvement_over: VeteranAD imitation
