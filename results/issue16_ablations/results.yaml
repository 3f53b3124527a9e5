# Issue 16 part 4: the paper's six ablation switches and the depth-supervision switch at the default
# pretraining budget, beside the full model's two training seeds (results/issue16_ablations/README.md).
# Rebuilt from the files here by
#   .venv/bin/python benchmarks/results_table.py results/issue16_ablations/results.yaml
tables:
  - title: "The ablations at the default pretraining budget (6 epochs on the same 5,916 demonstration frames; closed loop on test seeds 2000000-2000019, 20 per scenario; open loop on the 1,461 stored test frames)"
    per_scenario: true
    rows:
      - name: VeteranAD, all parts (the default imitation run, training seed 0)
        closed: [results/issue16_ablations/full_seed0/closed_loop, results/issue14_default_pretrain/imitation.pt]
        open: [results/issue16_ablations/full_seed0/open_loop, results/issue14_default_pretrain/imitation.pt]
        pretrain: results/issue14_default_pretrain/pretrain_metrics.json
      - name: VeteranAD, all parts, training seed 1
        closed: [results/issue16_ablations/full_seed1/closed_loop, results/issue14_default_pretrain/seed1/imitation.pt]
        open: [results/issue16_ablations/full_seed1/open_loop, results/issue14_default_pretrain/seed1/imitation.pt]
        pretrain: results/issue14_default_pretrain/seed1/pretrain_metrics.json
      - name: NAR decoding
        closed: [results/issue16_ablations/nar/closed_loop, results/issue16_ablations/nar/imitation.pt]
        open: [results/issue16_ablations/nar/open_loop, results/issue16_ablations/nar/imitation.pt]
        pretrain: results/issue16_ablations/nar/pretrain_metrics.json
      - name: w/o position-guided perception
        closed: [results/issue16_ablations/no_position_guided_perception/closed_loop, results/issue16_ablations/no_position_guided_perception/imitation.pt]
        open: [results/issue16_ablations/no_position_guided_perception/open_loop, results/issue16_ablations/no_position_guided_perception/imitation.pt]
        pretrain: results/issue16_ablations/no_position_guided_perception/pretrain_metrics.json
      - name: w/o position-guided planning
        closed: [results/issue16_ablations/no_position_guided_planning/closed_loop, results/issue16_ablations/no_position_guided_planning/imitation.pt]
        open: [results/issue16_ablations/no_position_guided_planning/open_loop, results/issue16_ablations/no_position_guided_planning/imitation.pt]
        pretrain: results/issue16_ablations/no_position_guided_planning/pretrain_metrics.json
      - name: w/o image cross-attention
        closed: [results/issue16_ablations/no_image_attention/closed_loop, results/issue16_ablations/no_image_attention/imitation.pt]
        open: [results/issue16_ablations/no_image_attention/open_loop, results/issue16_ablations/no_image_attention/imitation.pt]
        pretrain: results/issue16_ablations/no_image_attention/pretrain_metrics.json
      - name: w/o BEV cross-attention
        closed: [results/issue16_ablations/no_bev_attention/closed_loop, results/issue16_ablations/no_bev_attention/imitation.pt]
        open: [results/issue16_ablations/no_bev_attention/open_loop, results/issue16_ablations/no_bev_attention/imitation.pt]
        pretrain: results/issue16_ablations/no_bev_attention/pretrain_metrics.json
      - name: w/o agent cross-attention
        closed: [results/issue16_ablations/no_agent_attention/closed_loop, results/issue16_ablations/no_agent_attention/imitation.pt]
        open: [results/issue16_ablations/no_agent_attention/open_loop, results/issue16_ablations/no_agent_attention/imitation.pt]
        pretrain: results/issue16_ablations/no_agent_attention/pretrain_metrics.json
      - name: w/o depth supervision
        closed: [results/issue16_ablations/no_depth_supervision/closed_loop, results/issue16_ablations/no_depth_supervision/imitation.pt]
        open: [results/issue16_ablations/no_depth_supervision/open_loop, results/issue16_ablations/no_depth_supervision/imitation.pt]
        pretrain: results/issue16_ablations/no_depth_supervision/pretrain_metrics.json
