# The README's results table (benchmarks/results_table.py's default spec): the expert, the shipped imitation model
# and the shipped imitation + PPO checkpoints, every row on the same 50 test seeds per scenario (2000000-2000049)
# and every file under results/ in the repository.  Rebuilt by
#   .venv/bin/python benchmarks/results_table.py
# and checked against the README's copy by tests/test_results_table.py.
#
# closed / open: [eval run dir, policy key] of an rl_veteranad.eval.evaluate run (the key is the --policy name or the
# --checkpoint path as given to rl_veteranad.eval.evaluate: runs/cmp_*/best.pt are keys inside
# results/issue30_heads_vs_planning/test50/metrics.json, the checkpoints themselves are the ppo: files);
# pretrain / ppo: the training files the cost columns are read from.  closed_seeds (instead of closed): one
# [eval run dir, policy key] per training seed, with 95 % bootstrap intervals (envs.intervals); a single entry
# gives the interval over the test episodes alone.  improvement_over: the name of another row.
#
# Dropped: the earlier rows of this file (IDM + MOBIL, constant velocity, the 65,536-step imitation + PPO run,
# PPO from scratch at 65,536 steps, and the 8-epoch ablations, on 20 test seeds per scenario) named runs/ and
# runs/eval/ directories that were never shipped; their numbers are kept in docs/experiments.md, marked with the
# revision that recorded them.
tables:
  - title: "Closed loop on the test seeds 2000000-2000049 (50 per scenario, 200 episodes a row): the expert, imitation, imitation + PPO"
    per_scenario: true
    rows:
      - name: PDM-Closed-style expert (privileged)
        closed: [results/issue15_ppo/test50, pdm-closed]
      - name: VeteranAD imitation
        closed_seeds:
          - [results/issue15_ppo/test50, results/issue14_default_pretrain/imitation.pt]
        pretrain: results/issue14_default_pretrain/pretrain_metrics.json
      - name: imitation + PPO, configs/ppo.yaml recipe, 24 iterations, seed 0
        closed: [results/issue15_ppo/test50, results/issue15_ppo/penalty0/best.pt]
        pretrain: results/issue14_default_pretrain/pretrain_metrics.json
        ppo: results/issue15_ppo/penalty0/best.pt
      - name: imitation + PPO, configs/ppo.yaml recipe, 24 iterations, seed 1 (last.pt; its val never beat imitation)
        closed: [results/issue15_ppo/test50_seed1, results/issue15_ppo/penalty0_seed1/last.pt]
        pretrain: results/issue14_default_pretrain/pretrain_metrics.json
        ppo: results/issue15_ppo/penalty0_seed1/last.pt
      - name: imitation + PPO, short recipe, 12 iterations, seed 0
        closed: [results/issue16_short_ppo/test50, results/issue16_short_ppo/seed0/best.pt]
        pretrain: results/issue14_default_pretrain/pretrain_metrics.json
        ppo: results/issue16_short_ppo/seed0/best.pt
      - name: imitation + PPO, short recipe, 12 iterations, seed 1
        closed: [results/issue16_short_ppo/test50, results/issue16_short_ppo/seed1/last.pt]
        pretrain: results/issue14_default_pretrain/pretrain_metrics.json
        ppo: results/issue16_short_ppo/seed1/last.pt
      - name: imitation + PPO, short recipe, seeds 0 and 1 pooled
        closed_seeds:
          - [results/issue16_short_ppo/test50, results/issue16_short_ppo/seed0/best.pt]
          - [results/issue16_short_ppo/test50, results/issue16_short_ppo/seed1/last.pt]
        improvement_over: VeteranAD imitation
      - name: imitation + PPO, short recipe, seed 0 again, optim.train=planning (the default)
        closed: [results/issue30_heads_vs_planning/test50, runs/cmp_planning/best.pt]
        pretrain: results/issue14_default_pretrain/pretrain_metrics.json
        ppo: results/issue30_heads_vs_planning/planning/best.pt
      - name: imitation + PPO, short recipe, seed 0 again, optim.train=heads
        closed: [results/issue30_heads_vs_planning/test50, runs/cmp_heads/best.pt]
        pretrain: results/issue14_default_pretrain/pretrain_metrics.json
        ppo: results/issue30_heads_vs_planning/heads/best.pt
      - name: imitation + PPO, optim.train=heads, 245 iterations (250,880 env steps), seed 0 (best.pt by val, iteration 196)
        closed_seeds:
          - [results/issue31_ppo250k/test50, results/issue31_ppo250k/heads_s0/best.pt]
        improvement_over: VeteranAD imitation
        pretrain: results/issue14_default_pretrain/pretrain_metrics.json
        ppo: results/issue31_ppo250k/heads_s0/best.pt
      - name: imitation + PPO, optim.train=heads, reward.form=progress, 245 iterations (250,880 env steps), seed 0 (best.pt, iteration 245)
        closed_seeds:
          - [results/issue31_progress_reward/test50, results/issue31_progress_reward/heads_s0/best.pt]
        improvement_over: VeteranAD imitation
      - name: "oracle-driven-refine@2,2,0.2 on the imitation model (privileged: its argmax mode moved toward PDM-Closed's plan within the recipe's bounds, the perfect refinement DAgger's fit aims at)"
        closed: [results/issue31_dagger_window/test50_oracle_driven, "oracle-driven-refine@2,2,0.2:results/issue14_default_pretrain/imitation.pt"]
      - name: imitation + DAgger only, heads + F_BEV window (actor.refinement_bev=64), 16 iterations, seed 0 (last.pt)
        closed_seeds:
          - [results/issue31_dagger_window/test50, /tmp/runs/dagger_heads_valid_s0/last.pt]
        improvement_over: VeteranAD imitation
        pretrain: results/issue14_default_pretrain/pretrain_metrics.json
        ppo: results/issue31_dagger_window/dagger_s0/last.pt
      - name: the same with the PPO objective on and the L1 toward the reachable target, seed 0 (best.pt, iteration 16)
        closed_seeds:
          - [results/issue31_dagger_window/test50_ppo_dagger, /tmp/runs/ppo_dagger_reach_s0/best.pt]
        improvement_over: VeteranAD imitation
        pretrain: results/issue14_default_pretrain/pretrain_metrics.json
        ppo: results/issue31_dagger_window/ppo_dagger_s0/best.pt
      - name: PPO + DAgger at a tenth of the actor's step (optim.lr=1e-5), seed 0 (last.pt)
        closed_seeds:
          - [results/issue31_dagger_window/test50_ppo_dagger_lr1e5, /tmp/runs/ppo_dagger_lr1e5_s0/last.pt]
        improvement_over: VeteranAD imitation
        pretrain: results/issue14_default_pretrain/pretrain_metrics.json
        ppo: results/issue31_dagger_window/ppo_dagger_lr1e5_s0/last.pt
      - name: imitation + DAgger only, heads + F_BEV window, seeds 0, 1 and 2 pooled (seeds 1 and 2 with the L1 toward the reachable target)
        closed_seeds:
          - [results/issue31_dagger_window/test50, /tmp/runs/dagger_heads_valid_s0/last.pt]
          - [results/issue31_dagger_window/test50_dagger_s1, /tmp/runs/dagger_reach_s1/last.pt]
          - [results/issue31_dagger_window/test50_dagger_s2, /tmp/runs/dagger_reach_s2/last.pt]
        improvement_over: VeteranAD imitation
      - name: imitation + DAgger only, heads + F_BEV window + the ego status (actor.refinement_status=16), 16 iterations, seeds 0, 1 and 2 pooled (last.pt)
        closed_seeds:
          - [results/issue31_dagger_status/test50_status_s0, /tmp/runs/dagger_status_s0/last.pt]
          - [results/issue31_dagger_status/test50_status_s1, /tmp/runs/dagger_status_s1/last.pt]
          - [results/issue31_dagger_status/test50_status_s2, /tmp/runs/dagger_status_s2/last.pt]
        improvement_over: VeteranAD imitation
