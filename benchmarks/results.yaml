# The rows of the README's results tables (benchmarks/results_table.py).  closed / open: [eval run dir, policy key]
# of an envs.evaluate run; pretrain / ppo: the training runs behind the row (their cost is read from them).
# closed_seeds (instead of closed): one [eval run dir, policy key] per training seed; improvement_over: a row name.
tables:
  - title: "Closed loop (test seeds) and open loop (1461 test frames): baselines, imitation, PPO"
    per_scenario: true
    rows:
      - name: PDM-Closed-style expert (privileged)
        closed: [runs/eval/comparison, pdm-closed]
        open: [runs/eval/comparison_open_loop, pdm-closed]
      - name: IDM + MOBIL (privileged)
        closed: [runs/eval/comparison, idm]
      - name: constant velocity
        closed: [runs/eval/comparison, constant-velocity]
        open: [runs/eval/comparison_open_loop, constant-velocity]
      - name: PPO from scratch, agents MLP (privileged)
        closed: [runs/eval/scratch_mlp, runs/ppo_mlp/best.pt]
        open: [runs/eval/scratch_mlp_open_loop, runs/ppo_mlp/best.pt]
        ppo: runs/ppo_mlp/best.pt
      - name: PPO from scratch, VeteranAD actor
        closed: [runs/eval/scratch_veteranad, runs/ppo_scratch/best.pt]
        open: [runs/eval/scratch_veteranad_open_loop, runs/ppo_scratch/best.pt]
        ppo: runs/ppo_scratch/best.pt
      - name: VeteranAD imitation
        closed: [runs/eval/comparison, runs/pretrain/best.pt]
        open: [runs/eval/comparison_open_loop, runs/pretrain/best.pt]
        pretrain: runs/pretrain
      - name: VeteranAD imitation + PPO
        closed: [runs/eval/comparison, runs/ppo/best.pt]
        open: [runs/eval/comparison_open_loop, runs/ppo/best.pt]
        pretrain: runs/pretrain
        ppo: runs/ppo/best.pt
  - title: "The paper's ablations, imitation only (8 epochs on the same demonstrations)"
    per_scenario: true
    rows:
      - name: VeteranAD (AR, all parts)
        closed: [runs/eval/ablations/tiny_closed, runs/pretrain/best.pt]
        open: [runs/eval/comparison_open_loop, runs/pretrain/best.pt]
        pretrain: runs/pretrain
      - name: NAR decoding
        closed: [runs/eval/ablations/tiny_nar_closed, runs/ablations/tiny_nar/best.pt]
        open: [runs/eval/ablations/tiny_nar_open, runs/ablations/tiny_nar/best.pt]
        pretrain: runs/ablations/tiny_nar
      - name: w/o position-guided perception
        closed: [runs/eval/ablations/tiny_no_position_guided_perception_closed, runs/ablations/tiny_no_position_guided_perception/best.pt]
        open: [runs/eval/ablations/tiny_no_position_guided_perception_open, runs/ablations/tiny_no_position_guided_perception/best.pt]
        pretrain: runs/ablations/tiny_no_position_guided_perception
      - name: w/o position-guided planning
        closed: [runs/eval/ablations/tiny_no_position_guided_planning_closed, runs/ablations/tiny_no_position_guided_planning/best.pt]
        open: [runs/eval/ablations/tiny_no_position_guided_planning_open, runs/ablations/tiny_no_position_guided_planning/best.pt]
        pretrain: runs/ablations/tiny_no_position_guided_planning
      - name: w/o image cross-attention
        closed: [runs/eval/ablations/tiny_no_image_attention_closed, runs/ablations/tiny_no_image_attention/best.pt]
        open: [runs/eval/ablations/tiny_no_image_attention_open, runs/ablations/tiny_no_image_attention/best.pt]
        pretrain: runs/ablations/tiny_no_image_attention
      - name: w/o BEV cross-attention
        closed: [runs/eval/ablations/tiny_no_bev_attention_closed, runs/ablations/tiny_no_bev_attention/best.pt]
        open: [runs/eval/ablations/tiny_no_bev_attention_open, runs/ablations/tiny_no_bev_attention/best.pt]
        pretrain: runs/ablations/tiny_no_bev_attention
      - name: w/o agent cross-attention
        closed: [runs/eval/ablations/tiny_no_agent_attention_closed, runs/ablations/tiny_no_agent_attention/best.pt]
        open: [runs/eval/ablations/tiny_no_agent_attention_open, runs/ablations/tiny_no_agent_attention/best.pt]
        pretrain: runs/ablations/tiny_no_agent_attention
