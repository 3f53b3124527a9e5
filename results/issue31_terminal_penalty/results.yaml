# The progress reward with and without a terminal penalty for at-fault collisions (env.reward.terminal_penalty=5),
# 250k env steps of PPO with the heads only, beside the imitation model (test seeds 2000000-2000049, 50 per
# scenario); rebuilt by
#   .venv/bin/python benchmarks/results_table.py results/issue31_terminal_penalty/results.yaml
# The imitation row was evaluated at 53443b5 (results/issue31_ppo250k/test50), the progress row at f01b173, the
# terminal-penalty row at 5fabe3e, all on this host (see README.md: the imitation episodes reproduced exactly).
# Each row is one training seed: the intervals are over the test episodes alone (envs.intervals).
tables:
  - title: "The progress reward with and without a terminal penalty of 5 for at-fault collisions, 250k env steps (heads only), one training seed each, on the 50 test seeds per scenario"
    per_scenario: true
    rows:
      - name: VeteranAD imitation
        closed_seeds:
          - [results/issue31_ppo250k/test50, results/issue14_default_pretrain/imitation.pt]
        pretrain: results/issue14_default_pretrain/pretrain_metrics.json
      - name: imitation + PPO, heads only, 250,880 env steps, reward.form=progress, seed 0, best.pt (iteration 245, the last)
        closed_seeds:
          - [results/issue31_progress_reward/test50, results/issue31_progress_reward/heads_s0/best.pt]
        improvement_over: VeteranAD imitation
        pretrain: results/issue14_default_pretrain/pretrain_metrics.json
        ppo: results/issue31_progress_reward/heads_s0/best.pt
      - name: the same with reward.terminal_penalty=5, seed 0, best.pt (iteration 196)
        closed_seeds:
          - [results/issue31_terminal_penalty/test50, results/issue31_terminal_penalty/heads_s0/best.pt]
        improvement_over: VeteranAD imitation
        pretrain: results/issue14_default_pretrain/pretrain_metrics.json
        ppo: results/issue31_terminal_penalty/heads_s0/best.pt
